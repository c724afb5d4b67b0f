"""The learner the node builds from its configuration, and the inference snapshots taken of it.

One mapping from parameters to the learner (:func:`learner_from_params`), used by the node, the
offline command, the learner process and the benchmarks, so that they all train the same thing.
The ``*_from_params`` functions take the :class:`~airloop_ros.settings.NodeConfig` or the flat dict
(benches, the learner process); :func:`model_cfg` and :func:`labeler` take their sections.
"""

from __future__ import annotations

from collections.abc import Mapping

from airloop_core.learner import LifelongLearner
from airloop_core.memory import PoseLabeler
from airloop_ros.pipeline.records import Snapshot
from airloop_ros.settings import LabelsConfig, ModelConfig, NodeConfig, learner_config, node_config

__all__ = ["labeler", "labeler_from_params", "learner_from_params", "make_snapshot", "model_cfg",
           "model_cfg_from_params"]


def model_cfg(model: ModelConfig) -> dict:
    return dict(backbone=model.backbone, dim=model.dim, input_size=(model.input_height, model.input_width),
                imagenet_norm=model.imagenet_norm, freeze_stages=model.freeze_stages)


def labeler(labels: LabelsConfig) -> PoseLabeler:
    return PoseLabeler(labels.pos_dist_m, labels.pos_yaw_deg, labels.neg_dist_m, labels.neg_yaw_deg)


def model_cfg_from_params(p: NodeConfig | Mapping) -> dict:
    return model_cfg(p.model if isinstance(p, NodeConfig) else ModelConfig.from_params(p))


def labeler_from_params(p: NodeConfig | Mapping) -> PoseLabeler:
    return labeler(p.labels if isinstance(p, NodeConfig) else LabelsConfig.from_params(p))


def learner_from_params(p: NodeConfig | Mapping) -> LifelongLearner:
    cfg = node_config(p)
    m = model_cfg(cfg.model)
    if cfg.model.weights:
        m["weights"] = cfg.model.weights
    m["device"] = cfg.model.device
    # every learner setting through settings.learner_config: one mapping from parameters to the learner
    return LifelongLearner(m, learner_config(cfg), labeler=labeler(cfg.labels))


def make_snapshot(learner: LifelongLearner) -> Snapshot:
    model, version = learner.snapshot_model()  # eval mode, no gradients, consistent with version
    return Snapshot(int(version), model)
