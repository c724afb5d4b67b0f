"""The trainer: commands on its thread, memory pushes, snapshots, save / install, a failing step."""

from __future__ import annotations

import logging
import threading

import pytest

from airloop_core.memory import FrameMeta
from airloop_ros.database import KeyframeDatabase
from airloop_ros.keyframes import KeyframeSelector
from airloop_ros.params import validate
from airloop_ros.queues import DropOldestQueue
from airloop_ros.records import sidecar_path
from airloop_ros.retrieval import RetrievalState
from airloop_ros.stats import Stats
from airloop_ros.testing.synthetic import circle_route, place_image
from airloop_ros.testing import TINY, wait_for
from airloop_ros.trainer import Trainer, learner_from_params, make_snapshot


class Rig:
    def __init__(self, **over):
        self.p = validate(TINY | {"training.enabled": True, "labels.pos_dist_m": 1.5, "labels.neg_dist_m": 4.0}
                          | over)
        learner = learner_from_params(self.p)
        db = KeyframeDatabase(self.p["model.dim"], True, 90, keep_thumbnails=self.p["reembed.enabled"])
        self.retrieval = RetrievalState(db, make_snapshot(learner), self.p["reembed.enabled"])
        self.selector = KeyframeSelector(0.5, 15.0, 0.0)
        self.pushes = DropOldestQueue(64)
        self.envs, self.wakes = [], []
        self.stop = threading.Event()
        self.trainer = Trainer(self.p, learner, self.pushes, self.retrieval, self.selector, Stats(),
                               logging.getLogger("test"), self.envs.append, lambda: self.wakes.append(1),
                               lambda reason, detail: None, self.stop)
        self.thread = None

    def start(self):
        self.thread = threading.Thread(target=self.trainer.run, name="trainer-under-test", daemon=True)
        self.thread.start()

    def close(self):
        self.stop.set()
        self.trainer.notify()
        if self.thread:
            self.thread.join(30)

    def push_lap(self, env="a", t0=10.0):
        for stamp, pose, k, v in circle_route(16, 1.0, t0_s=t0):
            self.pushes.put((place_image(k, v, (60, 80)), FrameMeta(id=int(stamp), stamp=stamp, env=env, pose=pose)))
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


def test_commands_run_on_the_trainer_thread_and_errors_come_back(rig):
    r = rig(**{"training.enabled": False})
    r.start()
    assert r.trainer.call(lambda: threading.current_thread().name, 20) == "trainer-under-test"

    def bad():
        raise ValueError("bad command")
    with pytest.raises(ValueError, match="bad command"):
        r.trainer.call(bad, 20)


def test_keyframes_train_and_snapshots_wake_the_reembedder(rig):
    r = rig()
    r.start()
    r.push_lap()
    wait_for(lambda: r.trainer.stats.counts().get("snapshots", 0) >= 1, 60, "a snapshot")
    t = r.trainer
    assert t.learner.environments == ["a"] and t.memory_fill() == 16
    assert t.latest.version >= r.p["training.snapshot_every_steps"] and r.wakes
    assert r.retrieval.query.version == 0  # the trainer never moves the query model itself
    assert set(t.last_losses) >= {"triplet", "total"}


def test_a_failing_step_stops_training_but_not_the_thread(rig):
    r = rig()

    def failing():
        raise RuntimeError("injected")
    r.trainer.learner.step = failing
    r.start()
    r.push_lap()
    wait_for(lambda: r.trainer.training_error is not None, 60, "the failure")
    assert "injected" in r.trainer.training_error
    assert r.trainer.call(lambda: "still serving commands", 20) == "still serving commands"


def test_save_then_install_replaces_learner_database_and_environment(rig, tmp_path):
    state = str(tmp_path / "s.ckpt")
    a = rig()
    a.push_lap(env="garage")
    a.start()
    wait_for(lambda: a.trainer.learner.version >= 2, 60, "training steps")
    db = a.retrieval.db
    db.add(0, 10**9, "garage", None, "cam", [1.0] + [0.0] * 63, 0, None)
    a.selector.next_id = 5
    out = a.trainer.call(lambda: a.trainer.save(state, False), 20)
    assert out["path"] == state and not a.trainer.unsaved()
    b = rig()
    snap = b.trainer.install(state)
    t = b.trainer
    assert snap is t.latest is b.retrieval.query and snap.version == out["model_version"]
    assert len(b.retrieval.db) == 1 and b.selector.next_id == 5 and b.envs == ["garage"]
    assert b.retrieval.stale is True  # its descriptors (version 0) are older than the loaded model
    with pytest.raises(ValueError, match="dim"):
        rig(**{"model.dim": 32}).trainer.install(state)
    assert (tmp_path / "s.ckpt").exists() and (tmp_path / (sidecar_path("s.ckpt"))).exists()
