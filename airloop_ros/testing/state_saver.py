"""A process that saves a node state over and over: the victim of test/ros/pipeline/training/test_state_crashloop.py's kills.

A module of its own (not the test's) so that a forkserver child can import it by name.
"""

from __future__ import annotations

import logging
import os
import threading

import numpy as np

from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.settings import NodeConfig, validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.testing.harness import TINY
from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot
from airloop_ros.pipeline.training.trainer import Trainer

__all__ = ["save_forever"]


def save_forever(folder: str, saved) -> None:
    """Load the state in ``folder`` if any, then add keyframes and save, forever; ``saved.value``: the
    keyframes of the last save that completed."""
    cfg = NodeConfig.from_params(validate(TINY | {"state.directory": folder, "state_path": "state.ckpt"}))
    learner = learner_from_params(cfg)
    retrieval = RetrievalState(KeyframeDatabase(cfg.model.dim, True, 90, keep_thumbnails=True),
                               make_snapshot(learner), True)
    selector = KeyframeSelector(0.5, 15.0, 0.0)
    t = Trainer(cfg, learner, DropOldestQueue(4), retrieval, selector, Stats(), logging.getLogger("child"),
                lambda env: None, lambda: None, lambda reason, detail: None, threading.Event())
    if os.path.exists(os.path.join(folder, "state.ckpt")):
        t.install("state.ckpt")
    rng = np.random.default_rng(len(retrieval.db))
    while True:
        n = selector.next_id
        desc = rng.normal(size=cfg.model.dim).astype(np.float32)
        # thumbnails of noise: large enough that a write takes a while
        for k in range(n, n + 8):
            retrieval.db.add(k, (k + 1) * 10**9, "env", None, "cam", desc, 0,
                             rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
        selector.next_id = n + 8
        t.save("state.ckpt", include_memory=False)
        saved.value = n + 8
