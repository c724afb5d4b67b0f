"""State over services: save -> restart -> load continues with the same model version; services."""

from __future__ import annotations

import os

import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.srv import BeginEnvironment, LoadState, SaveState  # noqa: E402
from std_msgs.msg import String

from airloop_ros.pipeline.engine import sidecar_path
from airloop_ros.ros.qos import ENVIRONMENT_QOS
from airloop_ros.testing import circle_route, drive, wait_for, wait_matched, wait_settled


def test_save_restart_load_continues(ros, tmp_path):
    state = str(tmp_path / "state.ckpt")
    a = ros.airloop(state_path=state, training__enabled=True)
    probe = ros.probe()
    route = circle_route(n_places=16, laps=2.0, t0_s=100.0)
    drive(probe, a.engine, route)
    wait_for(lambda: a.engine.stats.counts().get("keyframes", 0) == len(route), 30, "keyframes")
    wait_for(lambda: a.engine.learner_version() >= 4, 60, "a few training steps")
    saved = probe.call(SaveState, "save_state", path="", include_memory=False)
    assert saved.success, saved.message
    # one file holds learner and keyframe database (no sidecar beside it)
    assert saved.path == state and os.path.exists(state) and not os.path.exists(sidecar_path(state))
    version = int(saved.model_version)
    assert version >= 4
    next_id = a.engine.selector.next_id
    assert next_id == len(route)
    ros.remove(a)

    # restart: loads state_path on start; training off so the version must stay exactly `version`
    # every keyframe publishes its best match (threshold off): the check is which match it is
    # appearance retrieval is what is checked here: no camera info, so no geometric verification
    b = ros.airloop(state_path=state, training__enabled=False, retrieval__min_similarity=-1.0,
                    verification__enabled=False)
    assert b.engine.learner_version() == version
    wait_matched(b, probe)
    assert b.engine.selector.next_id == next_id
    wait_for(lambda: b.engine.status()["database_version"] == version, 30, "database re-embedded")
    resp = probe.call(LoadState, "load_state", path="")
    assert resp.success and int(resp.model_version) == version, resp.message

    third = circle_route(n_places=16, laps=1.0, t0_s=500.0)  # a third lap, much later
    before = len(probe.got(probe.candidates))
    drive(probe, b.engine, third, image_fn=lambda k, v: __import__("airloop_ros.testing").testing.place_image(
        k, v + 2, (60, 80)))
    wait_for(lambda: b.engine.stats.counts().get("keyframes", 0) == len(third), 30, "keyframes after restart")
    wait_settled(b.engine)
    n = b.engine.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) - before == n, 20, "candidates after restart")
    cands = probe.got(probe.candidates)[before:]
    assert n == len(third)
    right = 0
    for c in cands:
        q, m = int(c.query_keyframe_id), int(c.match_keyframe_id)
        assert q >= next_id  # ids continue, never reused
        right += m < next_id and m % 16 == (q - next_id) % 16  # the same place, seen before the restart
        assert int(c.model_version) == version
    assert right >= 14, right


def test_services_and_environment_topic(ros, tmp_path):
    node = ros.airloop(training__enabled=True, training__min_frames=100, state__directory=str(tmp_path))
    probe = ros.probe()
    eng = node.engine
    r = probe.call(BeginEnvironment, "begin_environment", name="  ")
    assert not r.success and "non-empty" in r.message
    r = probe.call(BeginEnvironment, "begin_environment", name="office")
    assert r.success and r.previous == "default" and int(r.model_version) == 0
    assert eng.environment == "office"
    r = probe.call(BeginEnvironment, "begin_environment", name="office")
    assert r.success and "already" in r.message
    # the environment topic does the same
    pub = probe.create_publisher(String, "/airloop/environment", ENVIRONMENT_QOS)
    wait_for(lambda: pub.get_subscription_count() > 0, 20, "environment subscription")
    pub.publish(String(data="garage"))
    wait_for(lambda: eng.environment == "garage", 20, "environment from topic")
    assert eng.stats.counts().get("environment_switches", 0) == 2
    # keyframes are labelled with the environment they were seen in; the learner starts it
    drive(probe, eng, circle_route(4, 1.0, t0_s=10.0))
    wait_for(lambda: len(eng.db) == 4 and eng.status()["learner_environment"] == "garage", 20, "keyframes")
    assert {eng.db.record(i).env for i in range(4)} == {"garage"}
    assert eng.learner.environments == ["garage"]  # default and office never got a keyframe

    # save: explicit path; bad folder -> failure with a reason; load: bad file -> failure, state unchanged
    path = str(tmp_path / "explicit.ckpt")
    r = probe.call(SaveState, "save_state", path=path, include_memory=True)
    assert r.success and r.path == path and os.path.exists(path)
    r = probe.call(SaveState, "save_state", path=str(tmp_path / "missing" / "x.ckpt"), include_memory=False)
    assert not r.success and "missing" in r.message
    r = probe.call(SaveState, "save_state", path="", include_memory=False)
    assert not r.success and "state_path" in r.message
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"definitely not a checkpoint")
    r = probe.call(LoadState, "load_state", path=str(bad))
    assert not r.success and "bad.ckpt" in r.message and int(r.model_version) == 0
    r = probe.call(LoadState, "load_state", path=str(tmp_path / "none.ckpt"))
    assert not r.success
    assert len(eng.db) == 4  # unchanged by the failed loads
    r = probe.call(LoadState, "load_state", path=path)
    assert r.success and int(r.model_version) == 0
    assert eng.status()["learner_environment"] == "garage"
