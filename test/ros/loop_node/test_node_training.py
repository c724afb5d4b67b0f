"""The node's training over DDS: the learner process killed under load, idle consolidation, ~/consolidate.

Real rclpy in this process, a real learner child process (training.mode process) and a probe that
drives images and odometry: the node keeps describing and matching while its learner is killed
(diagnostics WARN with the reason, then a new learner); a node left without images consolidates
once on its own, re-embeds and saves; the service does the same on request, and an image arriving
ends it early.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.srv import Consolidate  # noqa: E402
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402

from airloop_ros.pipeline.training.state_file import read_state  # noqa: E402
from airloop_ros.testing import circle_route, drive, latest_status, place_image, wait_for  # noqa: E402

TRAIN = dict(training__enabled=True, training__min_frames=4, training__steps_per_keyframe=0.5,
             diagnostics__period_s=0.2, reembed__min_version_delta=1)


def _training(probe) -> dict:
    return latest_status(probe, ": training") or {}


def test_the_node_serves_while_its_learner_process_is_killed_and_restarted(ros):
    node = ros.airloop(training__mode="process", training__process_restart_s=0.5, **TRAIN)
    eng = node.engine
    probe = ros.probe()
    route = circle_route(16, 1.0, t0_s=10.0)
    drive(probe, eng, route)
    wait_for(lambda: _training(probe).get("learner_pid", "") not in ("", None), 30, "the learner's pid on diagnostics")
    seen_warn = []
    stop = threading.Event()

    def watch():   # every training status the node publishes while the test runs
        while not stop.is_set():
            st = _training(probe)
            if st.get("_level") == int.from_bytes(DiagnosticStatus.WARN, "little"):
                seen_warn.append(st["_message"])
            stop.wait(0.05)
    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        t0 = 100.0
        for kill in range(2):
            pid = int(_training(probe)["learner_pid"])
            os.kill(pid, signal.SIGKILL)
            processed = eng.stats.counts().get("frames_processed", 0)
            drive(probe, eng, circle_route(16, 1.0, t0_s=t0))   # the node goes on describing meanwhile
            t0 += 100.0
            wait_for(lambda: eng.stats.counts().get("frames_processed", 0) >= processed + 16, 30, "frames processed")
            wait_for(lambda: eng.stats.counts().get("learner_restarts", 0) == kill + 1, 60, "the restart")
            wait_for(lambda: _training(probe).get("learner_pid") not in ("", str(pid), None)
                     and _training(probe).get("_level") == int.from_bytes(DiagnosticStatus.OK, "little"),
                     30, "a new learner on diagnostics, OK again")
    finally:
        stop.set()
        watcher.join(5)
    assert any("learner process down (learner process killed by signal 9)" in m for m in seen_warn), seen_warn
    st = _training(probe)
    assert st["mode"] == "process" and st["learner_restarts"] == "2" and st["learner_keyframes_lost"] == "0"
    assert not eng.status()["drops"], eng.status()["drops"]   # nothing the node takes in was lost
    wait_for(lambda: eng.trainer.memory_fill() == len(eng.db), 30, "every keyframe in the new learner's memory")


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_an_idle_node_consolidates_once_and_the_service_on_request(ros, tmp_path, mode):
    state = tmp_path / "state.ckpt"
    node = ros.airloop(state_path=str(state), training__mode=mode, training__idle_after_s=1.0,
                       training__idle_steps=4, **TRAIN)
    eng = node.engine
    probe = ros.probe()
    drive(probe, eng, circle_route(16, 2.0, t0_s=10.0))   # two laps: revisits give positive pairs
    # no image for a second: one consolidation of 4 steps, the database moved to it, the state saved
    wait_for(lambda: eng.stats.counts().get("consolidations", 0) == 1 and state.exists(), 60, "idle consolidation")
    assert eng.stats.counts()["train_steps_idle"] == 4
    # the database moved to the consolidated model before the save (the process's learner may have
    # gone on with owed steps meanwhile: the learner part is from the moment of the save)
    saved = read_state(str(state), eng.p)
    assert len(saved.db) == 32 and min(saved.db.versions()) >= 4   # every keyframe re-embedded
    assert saved.learner.version >= max(saved.db.versions())
    stamp = os.stat(state).st_mtime_ns
    wait_for(lambda: _training(probe).get("consolidations") == "1", 20, "the count on diagnostics")
    assert eng.stats.counts()["consolidations"] == 1   # once per idle period, not again and again

    v = eng.learner_version()
    resp = probe.call(Consolidate, "consolidate", steps=3)
    # (>=: a learner process may go on with owed steps beside the consolidation's)
    assert resp.success and resp.steps_done == 3 and resp.model_version >= v + 3 and resp.saved, resp.message
    assert resp.reembedded and eng.db.version >= v + 3 and os.stat(state).st_mtime_ns > stamp

    # a long consolidation that an image ends: the robot moves again
    cli = probe.create_client(Consolidate, "/airloop_node/consolidate")
    wait_for(cli.service_is_ready, 20, "the service")
    fut = cli.call_async(Consolidate.Request(steps=1_000_000))
    wait_for(lambda: eng.stats.counts().get("train_steps_idle", 0) > 4 + 3 + 2, 60, "the long one under way")
    probe.odom(int(500e9), [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    probe.image(int(500e9), place_image(0, 5, (60, 80)))
    wait_for(fut.done, 60, "the response after the image")
    resp = fut.result()
    assert resp.success and 0 < resp.steps_done < 1_000_000
    probe.destroy_client(cli)


def test_consolidate_service_refuses_nothing_to_train_on_with_a_message(ros):
    node = ros.airloop(training__enabled=True, training__min_frames=1000)
    probe = ros.probe()
    resp = probe.call(Consolidate, "consolidate", steps=5)
    assert resp.success and resp.steps_done == 0 and not resp.saved   # an empty memory yields no triplet
    assert node.engine.stats.counts().get("consolidations") == 1


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_training_enabled_turned_off_and_on_at_runtime_over_dds(ros, mode):
    """ros2 param set training.enabled false stops the steps (the learner process too), true resumes them."""
    from rclpy.parameter import Parameter

    # free training (0 steps per keyframe): steps go on without new keyframes, so only the switch stops them
    node = ros.airloop(training__mode=mode, **{**TRAIN, "training__steps_per_keyframe": 0.0})
    probe = ros.probe()
    eng = node.engine
    route = circle_route(12, 4.0)
    drive(probe, eng, route[:20])
    steps = lambda: eng.stats.counts().get("train_steps", 0)  # noqa: E731
    wait_for(lambda: steps() > 0, 120, "training steps")
    assert node.set_parameters([Parameter("training.enabled", value=False)])[0].successful
    if mode == "process":   # the trainer thread tells the learner process
        wait_for(lambda: eng.trainer._held_sent, 30, "the learner process held")
    # the steps done before the switch reach the counters (the learner process reports in batches)
    last = {"n": -1, "since": time.monotonic()}

    def settled():
        n = steps()
        if n != last["n"]:
            last.update(n=n, since=time.monotonic())
        return time.monotonic() - last["since"] > 1.5
    wait_for(settled, 60, "the step count settled after the switch")
    before = steps()
    drive(probe, eng, route[20:32])
    time.sleep(1.0)   # long enough for several steps of this tiny model, had training gone on
    assert steps() <= before + 1
    assert node.set_parameters([Parameter("training.enabled", value=True)])[0].successful
    wait_for(lambda: steps() > before + 2, 120, "training resumed")


def test_turning_training_on_in_a_process_mode_node_started_without_it_needs_a_restart(ros):
    from rclpy.parameter import Parameter

    node = ros.airloop(training__mode="process", training__enabled=False)
    r = node.set_parameters([Parameter("training.enabled", value=True)])[0]
    assert not r.successful and "restart" in r.reason
    assert node.engine.p["training.enabled"] is False
