"""The engine's status: one view of every part for diagnostics and tests.

Holds no state of its own: each part's share is read from it (counters from
:class:`Stats` in one snapshot, the retrieval pair under its lock, the
trainer's values as single reads), so the view is consistent within each part.
The node's diagnostics publish it; the keys are part of the node's interface.
"""

from __future__ import annotations

from typing import Callable

from airloop_ros.pipeline.admission import Admission
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.settings import TrainingConfig
from airloop_ros.pipeline.training.trainer import Trainer

__all__ = ["StatusView"]


class StatusView:
    """``threads() -> {name: alive}`` comes from the engine, which starts them."""

    def __init__(self, training_cfg: TrainingConfig, stats: Stats, admission: Admission, trainer: Trainer,
                 retrieval: RetrievalState, frames: DropOldestQueue, pushes: DropOldestQueue,
                 selector: KeyframeSelector, threads: Callable[[], dict[str, bool]]):
        self.training_cfg = training_cfg  # memory_capacity (an adopted state may change it), enabled
        self.stats = stats
        self.admission = admission
        self.trainer = trainer
        self.retrieval = retrieval
        self.frames = frames
        self.pushes = pushes
        self.selector = selector
        self.threads = threads

    def __call__(self) -> dict:
        snap = self.stats.snapshot()
        t = self.trainer
        mem = t.memory_fill()
        r = self.retrieval.view()
        return {
            "counts": snap["counts"],
            "drops": snap["drops"],
            "rates": snap["rates"],
            "values": snap["values"],
            "image_stamps": self.admission.stamp_view(),
            "environment": self.admission.environment,
            "learner_environment": t.learner_env,
            "model_version": t.version,
            "query_model_version": r["query_model_version"],
            "database_version": r["database_version"],
            "database_size": r["database_size"],
            "thumbnail_bytes": r["thumbnail_bytes"],
            "memory_fill": mem,
            "memory_capacity": self.training_cfg.memory_capacity,
            "training_enabled": self.training_cfg.enabled,
            "training_error": t.training_error,
            "learner_down": t.learner_down,
            "learner_pid": t.learner_pid(),
            "last_losses": dict(t.last_losses),
            "image_queue": len(self.frames),
            "memory_queue": len(self.pushes),
            "threads": self.threads(),
            "next_keyframe_id": self.selector.next_id,
        }
