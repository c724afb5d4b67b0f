"""The trainer: commands on its thread, memory pushes, snapshots, save / install, a failing step."""

from __future__ import annotations

import os
import re
import threading

import numpy as np
import pytest

from airloop_core.memory import FrameMeta
from airloop_ros.pipeline.records import sidecar_path
from airloop_ros.settings import validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.testing import TINY, wait_for
from airloop_ros.testing.synthetic import place_image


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
    here = {"state.directory": str(tmp_path)}
    a = rig(**here)
    a.push_lap(env="garage")
    a.start()
    wait_for(lambda: a.trainer.learner.version >= 2, 60, "training steps")
    db = a.retrieval.db
    db.add(0, 10**9, "garage", None, "cam", [1.0] + [0.0] * 63, 0, None)
    a.selector.next_id = 5
    out = a.trainer.call(lambda: a.trainer.save(state, False), 20)
    assert out["path"] == state and not a.trainer.unsaved()
    b = rig(**here)
    snap = b.trainer.install(state)
    t = b.trainer
    assert snap is t.latest is b.retrieval.query and snap.version == out["model_version"]
    assert len(b.retrieval.db) == 1 and b.selector.next_id == 5 and b.envs == ["garage"]
    assert b.retrieval.stale is True  # its descriptors (version 0) are older than the loaded model
    with pytest.raises(ValueError, match="dim"):
        rig(**here, **{"model.dim": 32}).trainer.install(state)
    # the state file holds both parts, its keyframe store lies beside it: no sidecar, nothing else
    assert state_files(tmp_path) == ["<store>", "s.ckpt"] and not os.path.exists(sidecar_path(state))


def state_files(folder) -> list[str]:
    """The folder's files, each keyframe store of s.ckpt (s.ckpt.<id>.kfstore) shown as "<store>"."""
    return sorted("<store>" if re.fullmatch(r"s\.ckpt\.[0-9a-f]+\.kfstore", f) else f for f in os.listdir(folder))


# ---------------------------------------------------------------- state files: confinement, atomicity, config
def _with_keyframe(r, kid=0, env="garage"):
    r.retrieval.db.add(kid, (kid + 1) * 10**9, env, None, "cam", [1.0] + [0.0] * 63, 0, None)


def test_save_refuses_an_unrelated_file_and_paths_outside_the_state_directory(rig, tmp_path):
    box = tmp_path / "states"
    box.mkdir()
    r = rig(**{"state.directory": str(box)})
    victim = box / "notes.txt"
    victim.write_bytes(b"precious")
    with pytest.raises(ValueError, match="refusing to overwrite"):
        r.trainer.save(str(victim), False)
    with pytest.raises(ValueError, match="refusing to overwrite"):
        r.trainer.save("notes.txt", False)  # relative: inside the state directory
    assert victim.read_bytes() == b"precious" and sorted(os.listdir(box)) == ["notes.txt"]
    outside = tmp_path / "elsewhere.ckpt"
    for escape in ("../elsewhere.ckpt", str(outside)):
        with pytest.raises(ValueError, match="outside the state directory"):
            r.trainer.save(escape, False)
        with pytest.raises(ValueError, match="outside the state directory"):
            r.trainer.load(escape)
    (box / "link.ckpt").symlink_to(outside)
    with pytest.raises(ValueError, match="outside the state directory"):
        r.trainer.save("link.ckpt", False)
    assert not outside.exists() and r.trainer.stats.counts().get("saves", 0) == 0
    out = r.trainer.save("mine.ckpt", False)  # relative names land in the directory
    assert out["path"] == str(box / "mine.ckpt")
    r.trainer.save("mine.ckpt", False)  # our own checkpoint may be replaced
    free = rig(**{"state.directory": str(box), "state.allow_any_path": True})
    assert free.trainer.save(str(outside), False)["path"] == str(outside)
    with pytest.raises(ValueError, match="refusing to overwrite"):
        free.trainer.save(str(victim), False)  # allow_any_path still never clobbers a foreign file


def test_default_state_directory_follows_state_path(tmp_path):
    from airloop_ros.settings import StateConfig
    from airloop_ros.pipeline.training.state_file import resolve_state_path, state_directory
    p = StateConfig.from_params(validate(TINY | {"state_path": str(tmp_path / "run" / "s.ckpt")}))
    assert state_directory(p) == str(tmp_path / "run")
    assert resolve_state_path(p, "") == str(tmp_path / "run" / "s.ckpt")
    assert resolve_state_path(p, "other.ckpt") == str(tmp_path / "run" / "other.ckpt")
    assert state_directory(StateConfig.from_params(validate(TINY))) == os.path.expanduser("~/.ros/airloop")


def test_a_failing_database_part_leaves_the_previous_state(rig, tmp_path, monkeypatch):
    r = rig(**{"state.directory": str(tmp_path)})
    _with_keyframe(r)
    state = str(tmp_path / "s.ckpt")
    r.trainer.save(state, False)
    before = open(state, "rb").read()
    _with_keyframe(r, 1)

    def broken(*args, **kwargs):
        raise ValueError("injected database failure")
    monkeypatch.setattr(KeyframeDatabase, "state_arrays", broken)
    with pytest.raises(ValueError, match="injected"):
        r.trainer.save(state, False)
    monkeypatch.undo()
    # and a failure while the file itself is written (the container's last step)
    import airloop_core.atomic as atomic

    def no_fsync(fd):
        raise OSError("injected disk failure")
    monkeypatch.setattr(atomic.os, "fsync", no_fsync)
    with pytest.raises(OSError, match="injected disk failure"):
        r.trainer.save(state, False)
    monkeypatch.undo()
    assert open(state, "rb").read() == before and set(state_files(tmp_path)) == {"<store>", "s.ckpt"}
    assert r.trainer.unsaved() and r.trainer.stats.counts()["saves"] == 1
    back = rig(**{"state.directory": str(tmp_path)})
    back.trainer.install(state)
    assert back.retrieval.db.ids() == [0]


def test_a_state_made_with_other_settings_is_refused_or_adopted(rig, tmp_path):
    here = {"state.directory": str(tmp_path)}
    ft = rig(**here, **{"training.method": "finetune"})
    ft.trainer.save("ft.ckpt", False)
    big = rig(**here, **{"training.memory_capacity": 20000})
    big.trainer.save("big.ckpt", False)
    node = rig(**here)  # airloop, capacity 1000
    before = node.trainer.learner
    with pytest.raises(ValueError, match=r"training.method: file 'finetune', node 'airloop'"):
        node.trainer.load("ft.ckpt")
    with pytest.raises(ValueError, match=r"training.memory_capacity: file 20000, node 1000"):
        node.trainer.load("big.ckpt")
    assert node.trainer.learner is before and node.p["training.method"] == "airloop"
    other_model = rig(**here, **{"model.input_width": 96, "state.adopt_config": True})
    with pytest.raises(ValueError, match="model input_size"):
        other_model.trainer.load("ft.ckpt")  # a model configuration is never adopted
    adopting = rig(**here, **{"state.adopt_config": True})
    adopting.trainer.load("ft.ckpt")
    t = adopting.trainer
    assert t.learner.method == "finetune" and adopting.p["training.method"] == "finetune"
    assert "training.method: 'airloop' -> 'finetune'" in t.stats.get("state_adopted")


def test_the_nodes_negative_pool_applies_to_a_state_made_with_another(rig, tmp_path):
    here = {"state.directory": str(tmp_path)}
    uniform = rig(**here)
    uniform.trainer.save("u.ckpt", False)
    mining = rig(**here, **{"training.negative_pool": 8})   # no adopt_config needed: a sampling policy
    mining.trainer.load("u.ckpt")
    assert mining.trainer.learner.sampler.negative_pool == 8 and mining.trainer.learner.negative_pool == 8
    assert not mining.trainer.stats.get("state_adopted")


def test_an_old_two_file_state_still_loads(rig, tmp_path):
    r = rig(**{"state.directory": str(tmp_path)})
    _with_keyframe(r, 3, env="hall")
    r.selector.next_id = 4
    old = str(tmp_path / "old.ckpt")
    r.trainer.learner.save(old)  # the learner checkpoint alone ...
    arrays = r.retrieval.db.state_arrays(extra={"next_keyframe_id": 4, "environment": "hall"})
    # ... and a format-1 sidecar, strings as fixed-width columns
    table = [bytes(arrays["str_data"][a:b]).decode() for a, b in zip(arrays["str_offsets"][:-1],
                                                                      arrays["str_offsets"][1:])]
    legacy = {k: v for k, v in arrays.items() if not k.startswith("str_")}
    legacy |= {"format": np.array(1),
               **{k: np.array([table[i] for i in arrays[k]], dtype=str)
                  for k in ("envs", "keys", "frame_ids")}}
    KeyframeDatabase.write_arrays(sidecar_path(old), legacy)
    b = rig(**{"state.directory": str(tmp_path)})
    b.trainer.install(old)
    assert b.retrieval.db.ids() == [3] and b.retrieval.db.record(3).env == "hall" and b.selector.next_id == 4


def test_steps_per_keyframe_owes_steps_and_pays_those_owed_while_the_memory_filled(rig):
    r = rig(**{"training.steps_per_keyframe": 0.5, "training.min_frames": 4})
    r.start()

    def counts():
        return r.trainer.call(lambda: dict(r.trainer.stats.counts()), 20)

    r.push_lap(stop=2)   # 2 keyframes: 1 step owed, which a memory of 2 < min_frames cannot serve
    wait_for(lambda: r.trainer.stats.counts().get("train_steps_unservable", 0) >= 1, 60, "the step tried and waiting")
    assert counts().get("train_steps_owed_done", 0) == 0 and r.trainer.schedule.pending
    r.push_lap(start=2)  # the rest of the lap: 8 steps owed in all, the waiting one paid too
    wait_for(lambda: r.trainer.stats.counts().get("train_steps_owed_done", 0) == 8, 60, "all 8 owed steps done")
    c = counts()
    assert c["train_steps_owed"] == 8 and c.get("train_steps_forgiven", 0) == 0
    # the next keyframes owe their own steps, no more; nothing left due
    r.push_lap(t0=100.0)
    wait_for(lambda: r.trainer.stats.counts().get("train_steps_owed_done", 0) == 16, 60, "16 owed steps done")
    c = counts()
    assert c["train_steps_owed"] == 16 and c["train_steps_owed_done"] == 16
    assert not r.trainer.call(lambda: r.trainer.schedule.due, 20)


def test_steps_per_keyframe_zero_trains_freely(rig):
    r = rig(**{"training.steps_per_keyframe": 0.0, "training.min_frames": 4})
    r.start()
    r.push_lap()
    wait_for(lambda: r.trainer.stats.counts().get("train_steps", 0) > 16, 120, "more steps than keyframes")


def test_a_push_with_the_workers_trunk_output_is_stored_as_it_is(rig):
    from airloop_core.model.embed import trunk_features
    r = rig(**{"model.freeze_stages": 2, "training.store": "features", "training.min_frames": 100})
    learner = r.trainer.learner
    frame = place_image(1, 0, (60, 80))
    feats = trunk_features(learner.model, frame)[0] + np.float16(1.0)  # not what push would compute
    r.pushes.put((frame, FrameMeta(id=1, stamp=1.0, env="a", pose=None), feats))
    r.pushes.put((frame, FrameMeta(id=2, stamp=2.0, env="a", pose=None), None))  # no trunk output: push
    r.start()
    r.trainer.notify()
    wait_for(lambda: r.trainer.stats.counts().get("memory_pushes") == 2, 30, "two pushes")
    items = r.trainer.call(lambda: learner.memory.items([0, 1]), 20)
    np.testing.assert_array_equal(items[0], feats)
    np.testing.assert_array_equal(items[1], trunk_features(learner.model, frame)[0])
