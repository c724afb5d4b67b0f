"""Fixtures for node tests: real rclpy over DDS, in-process node + probe, always cleaned up.

The repository conftest has already put a ROS_DOMAIN_ID of this run's own in the
environment (before any rclpy.init). Helpers live in ``airloop_ros.testing``.
"""

from __future__ import annotations

import logging
import threading

import pytest

from airloop_core.memory import FrameMeta
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.settings import NodeConfig, validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.testing import TINY
from airloop_ros.testing.synthetic import circle_route, place_image
from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot
from airloop_ros.pipeline.training.trainer import Trainer


@pytest.fixture
def ros():
    # Only the tests that talk DDS need ROS and the built interface package.
    pytest.importorskip("rclpy")
    pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed (tools/setup_env.sh)")
    from airloop_ros.testing import RosHarness
    h = RosHarness()
    try:
        yield h
    finally:
        h.close()


class Rig:
    """A :class:`Trainer` on its own thread with the parts it talks to (no engine, no ROS)."""

    def __init__(self, **over):
        self.config = NodeConfig.from_params(validate(
            TINY | {"training.enabled": True, "labels.pos_dist_m": 1.5, "labels.neg_dist_m": 4.0} | over))
        learner = learner_from_params(self.config)
        reembed = self.config.reembed.enabled
        db = KeyframeDatabase(self.config.model.dim, True, 90, keep_thumbnails=reembed)
        self.retrieval = RetrievalState(db, make_snapshot(learner), reembed)
        self.selector = KeyframeSelector(0.5, 15.0, 0.0)
        self.pushes = DropOldestQueue(64)
        self.envs, self.wakes = [], []
        self.stop = threading.Event()
        self.trainer = Trainer(self.config, learner, self.pushes, self.retrieval, self.selector, Stats(),
                               logging.getLogger("test"), self.envs.append, lambda: self.wakes.append(1),
                               lambda reason, detail: None, self.stop)
        self.thread = None

    @property
    def p(self) -> dict:
        """The trainer's parameters now, flat (an adopted state's settings included)."""
        return self.config.to_params()

    def start(self):
        self.thread = threading.Thread(target=self.trainer.run, name="trainer-under-test", daemon=True)
        self.thread.start()

    def close(self):
        self.stop.set()
        self.trainer.notify()
        if self.thread:
            self.thread.join(30)
        self.trainer.close()   # the learner process of process mode

    def push_lap(self, env="a", t0=10.0, start=0, stop=None):
        """The keyframes ``start:stop`` of a 16-keyframe lap into the trainer's queue."""
        for stamp, pose, k, v in list(circle_route(16, 1.0, t0_s=t0))[start:stop]:
            self.pushes.put((place_image(k, v, (60, 80)), FrameMeta(id=int(stamp), stamp=stamp, env=env, pose=pose), None))
        self.trainer.notify()


@pytest.fixture
def rig():
    made = []

    def make(**over):
        r = Rig(**over)
        made.append(r)
        return r
    yield make
    for r in made:
        r.close()


@pytest.fixture
def engines():
    """``build(params) -> Engine``: engines of whole parameter dicts, stopped (no final save) at the end."""
    from airloop_ros.pipeline.engine import Engine

    made = []

    def build(params: dict):
        e = Engine(params)
        made.append(e)
        return e
    yield build
    for e in made:
        e.stop(final_save=False)

