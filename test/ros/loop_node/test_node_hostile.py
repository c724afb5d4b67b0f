"""Hostile or careless input over real DDS: huge strings, impossible stamps, lost frames, abused state services."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.srv import BeginEnvironment, LoadState, SaveState  # noqa: E402
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from airloop_ros.ros.qos import ENVIRONMENT_QOS  # noqa: E402
from airloop_ros.settings import validate  # noqa: E402
from airloop_ros.storage.database import MAX_ENVIRONMENT_BYTES, KeyframeDatabase  # noqa: E402
from airloop_ros.pipeline.training.state_file import write_state  # noqa: E402
from airloop_ros.testing import TINY, latest_status, place_image, wait_for  # noqa: E402
from airloop_ros.pipeline.training.learner_setup import learner_from_params  # noqa: E402

IMG = place_image(0, 0, (60, 80))


def values(node, part: str) -> dict:
    """key -> value of the node's diagnostics status named ``<node>: <part>`` (built now, not waited for)."""
    st, = [s for s in node.diagnostics().status if s.name.endswith(f": {part}")]
    return {kv.key: kv.value for kv in st.values}


def send(probe, eng, ns, frame_id="camera"):
    """One image over DDS; returns once the node's callback has taken it (accepted or not)."""
    before = eng.stats.counts().get("images", 0)
    probe.image(ns, IMG, frame_id=frame_id)
    wait_for(lambda: eng.stats.counts().get("images", 0) > before, 20, f"image at {ns} ns")


def test_huge_strings_and_impossible_stamps_are_refused_and_counted(ros):
    node = ros.airloop(training__enabled=False)
    probe = ros.probe()
    eng = node.engine
    send(probe, eng, 1_000_000_000, frame_id="c" * 100_000)
    send(probe, eng, -5_000_000_000)  # sec = -5
    send(probe, eng, 0)
    assert eng.stats.drops() == {"frame_id_too_long": 1, "stamp_not_positive": 2}
    probe.odom(-5_000_000_000, [0, 0, 0, 0, 0, 0, 1.0])
    wait_for(lambda: eng.stats.counts().get("odom", 0) == 1, 20, "odometry")
    assert eng.stats.drops()["stamp_not_positive"] == 3 and eng.history.latest_stamp is None
    send(probe, eng, 2_000_000_000)
    wait_for(lambda: len(eng.db) == 1, 20, "the one valid keyframe")
    assert eng.db.record(0).frame_id == "camera"

    r = probe.call(BeginEnvironment, "begin_environment", name="e" * 100_000)
    assert not r.success and f"limit is {MAX_ENVIRONMENT_BYTES} bytes" in r.message
    pub = probe.create_publisher(String, "/airloop/environment", ENVIRONMENT_QOS)
    wait_for(lambda: pub.get_subscription_count() > 0, 20, "environment subscription")
    pub.publish(String(data="n" * 1_000_000))
    wait_for(lambda: eng.stats.drops().get("environment_name_too_long", 0) == 1, 20, "long name counted")
    assert eng.environment == "default" and all(node.engine.alive().values())


def test_frames_lost_before_the_node_show_in_the_diagnostics(ros):
    node = ros.airloop(training__enabled=False, diagnostics__stale_after_s=0.0, diagnostics__period_s=0.2)
    probe = ros.probe()
    eng = node.engine
    t = 10.0
    for _ in range(30):  # a 10 Hz camera, every frame delivered
        t += 0.1
        send(probe, eng, round(t * 1e9))
    ok = values(node, "inputs")
    assert ok["image_stamp_gaps"] == "0" and ok["image_received_ratio"] == "1.00"
    for _ in range(30):  # the same camera, 9 of every 10 frames lost on the way
        t += 1.0
        send(probe, eng, round(t * 1e9))

    def all_seen():
        st = latest_status(probe, "inputs")
        return st is not None and st["image_stamp_gaps"] == "30"
    wait_for(all_seen, 20, "diagnostics after the last image")
    st = latest_status(probe, "inputs")
    assert st["_level"] == DiagnosticStatus.WARN[0] and "image loss" in st["_message"]
    assert st["image_frames_missing"] == str(30 * 9)
    assert st["image_stamp_rate_hz"] == "10.00" and float(st["image_received_ratio"]) < 0.5


def _state(path, **over):
    p = validate(TINY | over)
    write_state(str(path), learner_from_params(p).state_dict(), KeyframeDatabase(p["model.dim"]).state_arrays())


def test_state_services_stay_in_their_directory_and_refuse_foreign_settings(ros, tmp_path):
    box = tmp_path / "states"
    box.mkdir()
    victim = box / "notes.txt"
    victim.write_bytes(b"precious")
    node = ros.airloop(training__enabled=False, state__directory=str(box))
    probe = ros.probe()
    for path in (str(victim), "notes.txt"):
        r = probe.call(SaveState, "save_state", path=path, include_memory=False)
        assert not r.success and "refusing to overwrite" in r.message
    assert victim.read_bytes() == b"precious" and sorted(os.listdir(box)) == ["notes.txt"]
    for path in ("../escape.ckpt", str(tmp_path / "escape.ckpt")):
        r = probe.call(SaveState, "save_state", path=path, include_memory=False)
        assert not r.success and "outside the state directory" in r.message
        r = probe.call(LoadState, "load_state", path=path)
        assert not r.success and "outside the state directory" in r.message
    assert sorted(os.listdir(tmp_path)) == ["states"]

    _state(box / "ft.ckpt", **{"training.method": "finetune"})
    _state(box / "big.ckpt", **{"training.memory_capacity": 20000})
    r = probe.call(LoadState, "load_state", path="ft.ckpt")
    assert not r.success and "training.method: file 'finetune', node 'airloop'" in r.message
    r = probe.call(LoadState, "load_state", path="big.ckpt")
    assert not r.success and "training.memory_capacity: file 20000, node 1000" in r.message
    train = values(node, "training")
    assert train["method"] == "airloop" and train["memory_capacity"] == "1000" and train["state_adopted"] == ""
    assert node.engine.learner.method == "airloop" and node.engine.learner.memory_capacity == 1000

    r = probe.call(SaveState, "save_state", path="mine.ckpt", include_memory=False)
    assert r.success and r.path == str(box / "mine.ckpt")
    # no sidecar: each state is its file plus the keyframe store beside it (<state>.<id>.kfstore)
    files = sorted(os.listdir(box))
    assert [f for f in files if not f.endswith(".kfstore")] == ["big.ckpt", "ft.ckpt", "mine.ckpt", "notes.txt"]
    assert {f.split(".ckpt.")[0] for f in files if f.endswith(".kfstore")} <= {"big", "ft", "mine"}
    assert any(f.startswith("mine.ckpt.") for f in files)
    np.testing.assert_equal(probe.call(LoadState, "load_state", path="mine.ckpt").success, True)


def test_adopting_a_state_shows_in_the_diagnostics(ros, tmp_path):
    _state(tmp_path / "ft.ckpt", **{"training.method": "finetune"})
    node = ros.airloop(training__enabled=False, state_path=str(tmp_path / "ft.ckpt"), state__adopt_config=True)
    train = values(node, "training")
    assert train["method"] == "finetune" and "'airloop' -> 'finetune'" in train["state_adopted"]
    assert node.engine.learner.method == "finetune"
