"""The learner the node builds from its parameters, and the inference snapshots taken of it.

One mapping from parameters to the learner (:func:`learner_from_params`), used by the node, the
offline command, the learner process and the benchmarks, so that they all train the same thing.
"""

from __future__ import annotations

from airloop_core.learner import LifelongLearner
from airloop_core.memory import PoseLabeler

from .params import learner_config
from .records import Snapshot

__all__ = ["labeler_from_params", "learner_from_params", "make_snapshot", "model_cfg_from_params"]


def model_cfg_from_params(p: dict) -> dict:
    return dict(backbone=p["model.backbone"], dim=p["model.dim"],
                input_size=(p["model.input_height"], p["model.input_width"]),
                imagenet_norm=p["model.imagenet_norm"], freeze_stages=p["model.freeze_stages"])


def labeler_from_params(p: dict) -> PoseLabeler:
    return PoseLabeler(p["labels.pos_dist_m"], p["labels.pos_yaw_deg"], p["labels.neg_dist_m"],
                       p["labels.neg_yaw_deg"])


def learner_from_params(p: dict) -> LifelongLearner:
    model_cfg = model_cfg_from_params(p)
    if p["model.weights"]:
        model_cfg["weights"] = p["model.weights"]
    model_cfg["device"] = p["model.device"]
    # every learner setting through params.learner_config: one mapping from parameters to the learner
    return LifelongLearner(model_cfg, learner_config(p), labeler=labeler_from_params(p))


def make_snapshot(learner: LifelongLearner) -> Snapshot:
    model, version = learner.snapshot_model()  # eval mode, no gradients, consistent with version
    return Snapshot(int(version), model)
