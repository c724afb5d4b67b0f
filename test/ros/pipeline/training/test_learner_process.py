"""The learner in its own process (training.mode process): training, snapshots, state, faults.

A :class:`Trainer` on its thread (the ``rig`` fixture) with a real child process: steps run there,
snapshots come back through the shared slots, a save asks the child for its state, and a child
killed with SIGKILL or failing on an exception is restarted from its restore point with the
keyframes it had replayed. Over DDS with the node: test_node_training.py.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
import torch

from airloop_ros.pipeline.training.state_file import read_state
from airloop_ros.testing import wait_for
from airloop_ros.pipeline.training.weight_slots import SharedSlots, read_weights, weight_layout, write_weights

PROCESS = {"training.mode": "process", "training.min_frames": 4, "training.steps_per_keyframe": 0.5,
           "training.process_restart_s": 0.1, "training.snapshot_every_steps": 1}  # every step: the last one too


def _weights(model) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items() if v.is_floating_point()}


def _counts(r) -> dict:
    return r.trainer.stats.counts()


def test_shared_slots_carry_every_floating_tensor_of_a_model_exactly(rig):
    r = rig()
    model = r.trainer.learner.model
    layout = weight_layout(model)
    n = layout[-1][2] + int(np.prod(layout[-1][1]))
    slots = SharedSlots(n)
    with torch.no_grad():
        for t in model.parameters():
            t.add_(torch.randn_like(t))
    write_weights(model, layout, slots.slots[1])
    other = r.trainer.latest.model          # the untouched start: every tensor differs before the copy
    assert any(not torch.equal(a, _weights(other)[k]) for k, a in _weights(model).items())
    read_weights(other, layout, slots.slots[1])
    for k, a in _weights(model).items():
        assert torch.equal(a, _weights(other)[k]), k
    os.close(slots.fd)


def test_steps_run_in_the_child_and_its_snapshots_reach_the_node(rig):
    r = rig(**PROCESS)
    start = _weights(r.trainer.latest.model)
    r.start()
    r.push_lap()   # 16 keyframes: 8 steps owed
    wait_for(lambda: _counts(r).get("train_steps_owed_done", 0) == 8, 60, "the 8 owed steps")
    pid = r.trainer.learner_pid()
    assert pid is not None and pid != os.getpid()
    assert _counts(r)["train_steps_owed"] == 8 and _counts(r)["memory_pushes"] == 16
    wait_for(lambda: r.trainer.latest.version == 8, 20, "the newest snapshot")
    assert r.trainer.version == 8 and r.trainer.memory_fill() == 16 and r.trainer.learner_env == "a"
    moved = _weights(r.trainer.latest.model)
    assert any(not torch.equal(moved[k], start[k]) for k in start)   # trained weights, not the start
    assert len(r.wakes) >= 1                                        # the re-embedder was told
    # the node's copy gave its memory to the child: no second copy in the node's RAM
    assert len(r.trainer.learner.memory) == 0


def test_a_save_holds_the_childs_learner_and_memory(rig, tmp_path):
    r = rig(**PROCESS, **{"state.directory": str(tmp_path)})
    r.start()
    r.push_lap()
    wait_for(lambda: _counts(r).get("train_steps_owed_done", 0) == 8 and r.trainer.latest.version == 8, 60,
             "the 8 owed steps and their snapshot")
    out = r.trainer.call(lambda: r.trainer.save("s.ckpt", include_memory=True), 60)
    assert out["model_version"] == 8
    loaded = read_state(str(tmp_path / "s.ckpt"), r.p)
    assert loaded.learner.version == 8 and len(loaded.learner.memory) == 16
    for k, v in _weights(loaded.learner.model).items():  # the weights the child had at that step
        assert torch.allclose(v, _weights(r.trainer.latest.model)[k]), k


def test_a_state_that_comes_after_its_request_gave_up_is_dropped_and_its_file_closed(rig, monkeypatch, tmp_path):
    from airloop_ros.pipeline.training import learner_process
    spooled = []

    def spool(conn):   # the real receiver; the test keeps the files it made
        fh = real(conn)
        spooled.append(fh)
        return fh
    real = learner_process.receive_spooled
    monkeypatch.setattr(learner_process, "receive_spooled", spool)
    r = rig(**PROCESS, **{"state.directory": str(tmp_path)})
    r.start()
    r.push_lap()
    wait_for(lambda: _counts(r).get("train_steps_owed_done", 0) == 8, 60, "the 8 owed steps")
    remote = r.trainer.remote
    with pytest.raises(RuntimeError, match="did not answer 'state'"):
        r.trainer.call(lambda: remote.request("state", True, timeout=0.0), 60)
    wait_for(lambda: _counts(r).get("learner_late_replies", 0) == 1, 30, "the late state, counted")
    assert r.trainer.call(lambda: (remote._replies, remote._waiting), 10) == ({}, set())
    late = [fh for fh in spooled if fh is not remote.restore]
    assert late and all(fh.closed for fh in late)
    out = r.trainer.call(lambda: r.trainer.save("s.ckpt", include_memory=False), 60)   # later requests still answered
    assert out["model_version"] >= 8


def test_memory_operations_count_the_same_in_both_modes(rig):
    counts = {}
    for mode in ("thread", "process"):
        r = rig(**{**PROCESS, "training.mode": mode, "training.enabled": True, "training.steps_per_keyframe": 0.0,
                   "training.min_frames": 1000})
        r.start()
        r.push_lap()
        wait_for(lambda: r.trainer.memory_fill() == 16, 60, "16 keyframes stored")
        ids = [int(s) for s in range(10, 26)]
        r.trainer.apply("mark_positive", ids[0], ids[5])
        r.trainer.apply("mark_positive", ids[0], 999999)     # not in the memory
        r.trainer.apply("update_poses", np.array(ids[:3], np.uint64), np.tile([0, 0, 0, 0, 0, 0, 1.0], (3, 1)))
        wait_for(lambda: _counts(r).get("backend_pose_updates") is not None, 30, "the operations applied")
        counts[mode] = {k: _counts(r).get(k) for k in ("positive_labels", "positive_labels_not_stored",
                                                       "backend_pose_updates")}
        r.close()
    assert counts["thread"] == counts["process"] == {"positive_labels": 1, "positive_labels_not_stored": 1,
                                                     "backend_pose_updates": 3}


@pytest.mark.parametrize("fault", ["kill", "raise"])
def test_a_dead_learner_is_restarted_with_its_memory_and_the_node_keeps_the_last_snapshot(rig, fault):
    r = rig(**PROCESS)
    r.start()
    r.push_lap()
    wait_for(lambda: _counts(r).get("train_steps_owed_done", 0) == 8, 60, "the 8 owed steps")
    wait_for(lambda: r.trainer.latest.version == 8, 20, "the newest snapshot")
    for round_ in range(2):
        pid = r.trainer.learner_pid()
        served = r.trainer.latest
        if fault == "kill":
            os.kill(pid, signal.SIGKILL)
        else:
            r.trainer.submit(lambda: r.trainer.remote.send("no_such_message", logged=False))
        wait_for(lambda: _counts(r).get("learner_failures", 0) == round_ + 1, 30, "the failure noticed")
        reason = r.trainer.stats.get("learner_last_failure")
        assert ("signal 9" in reason) if fault == "kill" else ("unknown message 'no_such_message'" in reason)
        assert r.trainer.latest is served          # retrieval goes on with the last snapshot meanwhile
        wait_for(lambda: _counts(r).get("learner_restarts", 0) == round_ + 1 and r.trainer.learner_down is None,
                 60, "the restart")
        assert r.trainer.learner_pid() not in (None, pid)
    # restarted from the last snapshot, with the 16 keyframes replayed into the new child's memory
    wait_for(lambda: r.trainer.memory_fill() == 16, 30, "the memory replayed")
    assert _counts(r).get("learner_keyframes_lost", 0) == 0 and _counts(r)["memory_pushes"] == 16
    r.push_lap(t0=100.0)   # and it trains on: 8 more owed steps, from version 8 on
    wait_for(lambda: _counts(r).get("train_steps_owed_done", 0) == 16, 60, "8 more steps after the restarts")
    wait_for(lambda: r.trainer.version == 16 and r.trainer.memory_fill() == 32, 20, "version and memory")


def test_the_restart_back_off_doubles_on_quick_deaths_and_starts_over_once_a_learner_stays_up(rig, monkeypatch):
    from airloop_ros.pipeline.training import learner_process, trainer as trainer_module
    monkeypatch.setattr(trainer_module, "STABLE_S", 8.0)   # far longer than a restart takes here
    starts = []
    real_start = learner_process.LearnerProcess.start

    def start(self, *a, **kw):   # when each start began: the learner counts as up from then
        starts.append(time.monotonic())
        return real_start(self, *a, **kw)
    monkeypatch.setattr(learner_process.LearnerProcess, "start", start)
    r = rig(**PROCESS)   # process_restart_s 0.1
    r.start()
    wait_for(lambda: r.trainer.learner_pid() is not None, 30, "the learner")
    for n in (1, 2):   # each killed at once: the wait before the next restart doubles
        pid = r.trainer.learner_pid()
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: _counts(r).get("learner_restarts", 0) == n and r.trainer.learner_pid() not in (None, pid),
                 30, f"restart {n}")
        assert r.trainer._backoff == pytest.approx(0.1 * 2 ** n)
        assert r.trainer._up_since <= starts[-1]   # up from the start of its start, not from its end
    wait_for(lambda: r.trainer._backoff == pytest.approx(0.1), 30, "the back-off starting over")
    assert time.monotonic() - r.trainer._up_since > 8.0


def test_consolidation_runs_the_steps_in_either_mode_and_an_interrupt_ends_it(rig):
    for mode in ("thread", "process"):
        r = rig(**{**PROCESS, "training.mode": mode, "training.steps_per_keyframe": 0.0001})
        r.start()
        r.push_lap()
        wait_for(lambda: r.trainer.memory_fill() == 16, 60, "16 keyframes stored")
        v0 = r.trainer.version
        out = r.trainer.call(lambda: r.trainer.consolidate(5, save=False), 60)
        assert out["steps"] == 5 and out["model_version"] == v0 + 5 and r.trainer.latest.version == v0 + 5, mode
        assert _counts(r)["train_steps_idle"] == 5 and _counts(r)["consolidations"] == 1
        end = time.monotonic() + 1.0   # the robot moves again after a second
        out = r.trainer.call(lambda: r.trainer.consolidate(100000, save=False,
                                                           interrupt=lambda: time.monotonic() > end), 60)
        assert 0 < out["steps"] < 100000, mode          # ended by the interrupt, not by the count
        with pytest.raises(ValueError, match="steps must be an integer >= 0"):
            r.trainer.call(lambda: r.trainer.consolidate(-1), 10)
        r.close()


def test_a_save_while_the_learner_is_down_restarts_it_at_once_and_holds_everything(rig, tmp_path):
    r = rig(**{**PROCESS, "state.directory": str(tmp_path), "training.process_restart_s": 3600.0})
    r.start()
    r.push_lap()
    wait_for(lambda: _counts(r).get("train_steps_owed_done", 0) == 8 and r.trainer.latest.version == 8, 60,
             "the 8 owed steps and their snapshot")
    os.kill(r.trainer.learner_pid(), signal.SIGKILL)
    wait_for(lambda: r.trainer.learner_down is not None, 30, "the failure noticed")
    r.push_lap(t0=100.0)   # keyframes that arrive while the learner is down wait in the log
    wait_for(lambda: len(r.trainer.remote.log) == 32, 30, "16 more keyframes logged")
    # the back-off (an hour here) is not waited out: the save restarts the learner and asks it
    out = r.trainer.call(lambda: r.trainer.save("s.ckpt", include_memory=True), 120)
    loaded = read_state(str(tmp_path / "s.ckpt"), r.p)
    assert out["model_version"] >= 8 and len(loaded.learner.memory) == 32
    assert _counts(r)["learner_restarts"] == 1 and r.trainer.learner_down is None
    # the 16 the dead learner had taken were replayed, not counted again; the 16 it never saw are new
    wait_for(lambda: _counts(r)["memory_pushes"] == 32 and _counts(r)["train_steps_owed"] == 16, 30,
             "the new keyframes counted and owed once")
    assert _counts(r)["learner_replayed"] == 16


def test_steps_a_killed_learner_still_owed_are_paid_by_its_successor(rig):
    r = rig(**PROCESS)
    r.start()
    r.trainer.hold(True)   # owe steps without paying them: 16 keyframes, 8 owed, none run
    r.push_lap()
    wait_for(lambda: r.trainer.memory_fill() == 16 and r.trainer.remote.credit == 8, 60,
             "8 steps owed and reported by the child")
    assert _counts(r)["train_steps_owed"] == 8 and _counts(r).get("train_steps_owed_done", 0) == 0
    pid = r.trainer.learner_pid()
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: _counts(r).get("learner_restarts", 0) == 1 and r.trainer.learner_down is None, 60, "the restart")
    r.trainer.hold(False)
    # the new child owes what the dead one did: all 8 are paid, none owed twice
    wait_for(lambda: _counts(r).get("train_steps_owed_done", 0) == 8, 60, "the 8 carried steps")
    assert _counts(r)["train_steps_owed"] == 8 and _counts(r)["learner_steps_carried"] == 8
    wait_for(lambda: r.trainer.remote.credit == 0, 20, "nothing owed after")
