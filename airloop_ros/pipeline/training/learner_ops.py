"""What the node does to its learner's memory, written once for both training modes.

The trainer applies these to a :class:`~airloop_core.learner.LifelongLearner` on its own thread
(``training.mode`` thread) or sends them to the learner process, which applies the same functions
there (:mod:`airloop_ros.pipeline.training.learner_process`). Each returns what happened as events the node's side
counts: ``("count", name, n)`` and ``("drop", reason, detail)``, so that counters read the same in
both modes.
"""

from __future__ import annotations

import numpy as np

from airloop_core.learner import LifelongLearner
from airloop_core.memory import FrameMeta

__all__ = ["OPS", "STEP_COUNTERS", "apply"]

# The counter of a step that ran, by why it ran: owed by the keyframe schedule
# (training.steps_per_keyframe), free (no schedule: steps_per_keyframe 0), extra (free CPU,
# training.max_steps_per_s) or idle (a consolidation). train_steps counts them all.
STEP_COUNTERS = {"owed": "train_steps_owed_done", "free": "train_steps_free", "extra": "train_steps_extra",
                 "idle": "train_steps_idle"}

Event = tuple


def push(learner: LifelongLearner, frame, feats, meta: FrameMeta) -> list[Event]:
    """A keyframe into the memory: the worker's trunk output when the memory stores features (no
    second pass), else the frame. Starts the keyframe's environment first when it is a new one."""
    events = []
    if not (learner.env_active and learner.env_name == meta.env):
        prev = learner.env_name if learner.env_active else None
        learner.begin_environment(meta.env)
        events.append(("count", "environments", 1))
        events.append(("env", prev, meta.env))
    if feats is not None and learner.store == "features":
        learner.push_features(np.asarray(feats), meta)
    else:
        learner.push(frame, meta)
    events.append(("count", "memory_pushes", 1))
    return events


def mark_positive(learner: LifelongLearner, query_id: int, match_id: int) -> list[Event]:
    """A verified loop is a positive pair whatever the poses say (verification.positive_labels)."""
    ok = learner.memory.mark_positive(query_id, match_id)
    return [("count", "positive_labels" if ok else "positive_labels_not_stored", 1)]


def cross_session_positive(learner: LifelongLearner, query_id: int, match_id: int, rgb, meta) -> list[Event]:
    """The older session's keyframe (its stored thumbnail ``rgb``; None when its store has none) into
    the memory unless it is there, then the pair marked positive; the older view inherits the query's
    negatives, so it is an anchor too (today's places far from the query are far from it)."""
    memory = learner.memory
    if memory.slot_of(match_id) is None:
        if rgb is None:
            return [("drop", "cross_session_positive_no_image",
                     f"older keyframe {match_id} has no stored thumbnail to train on (reembed.enabled keeps them)")]
        learner.push(rgb, meta)
    ok = memory.mark_positive(query_id, match_id)
    events = [("count", "cross_session_positives" if ok else "cross_session_positives_not_stored", 1)]
    if ok:
        events.append(("count", "cross_session_negatives", memory.share_negatives(query_id, match_id)))
    return events


def update_poses(learner: LifelongLearner, ids, poses) -> list[Event]:
    """Relabel with the backend's optimised poses (labels.pose_source backend)."""
    return [("count", "backend_pose_updates", learner.memory.update_poses(ids, poses))]


OPS = {"push": push, "mark_positive": mark_positive, "cross_session_positive": cross_session_positive,
       "update_poses": update_poses}


def apply(learner: LifelongLearner, name: str, args: tuple) -> list[Event]:
    """``OPS[name](learner, *args)``; a failure is a drop event (``<name>_error``), never an exception."""
    try:
        return OPS[name](learner, *args)
    except Exception as exc:  # bad data in one keyframe must not stop training
        return [("drop", f"{'memory_push' if name == 'push' else name}_error", f"{type(exc).__name__}: {exc}")]
