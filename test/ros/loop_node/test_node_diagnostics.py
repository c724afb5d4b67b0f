"""Diagnostics over DDS: the inputs status turns STALE while an input is silent, names which one,
and is OK again once both arrive; hardware_id and status names are the node's name."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_ros.testing import (  # noqa: E402
    latest_status,
    place_image,  # noqa: E402
    wait_for,
)

STALE, OK = 3, 0


def test_silent_inputs_are_stale_until_they_arrive(ros):
    node = ros.airloop(training__enabled=False, diagnostics__stale_after_s=1.0)
    probe = ros.probe()
    wait_for(lambda: (latest_status(probe, "inputs") or {}).get("_level") == STALE, 20, "STALE before any input")
    d = latest_status(probe, "inputs")
    assert "no image for" in d["_message"] and "no odometry for" in d["_message"]
    assert float(d["image_silent_s"]) >= 1.0
    arr = probe.got(probe.diagnostics)[-1]
    assert {s.name for s in arr.status} == {f"/airloop_node: {p}" for p in ("inputs", "training", "retrieval")}
    assert {s.hardware_id for s in arr.status} == {"/airloop_node"}

    # odometry alone: only the camera is still named. Each message is sent once the node has
    # counted the previous one, with a newer stamp: nothing queues up, nothing is dropped.
    counts = node.engine.stats.counts
    pose = np.array([0.0, 0, 0, 0, 0, 0, 1])
    stamp = [1_000_000_000]

    def send(image=None):
        key = "images" if image is not None else "odom"
        if counts().get(key, 0) < send.sent.get(key, 0):
            return   # the previous one is still on its way
        stamp[0] += 50_000_000
        probe.odom(stamp[0], pose)
        send.sent["odom"] = send.sent.get("odom", 0) + 1
        if image is not None:
            probe.image(stamp[0], image)
            send.sent["images"] = send.sent.get("images", 0) + 1
    send.sent = {}

    def only_camera_silent():
        send()
        d = latest_status(probe, "inputs") or {}
        return d.get("_level") == STALE and "no odometry" not in d["_message"] and "no image" in d["_message"]
    wait_for(only_camera_silent, 20, "STALE naming the camera only")

    image = place_image(0, 0, (60, 80))

    def fresh():
        send(image)
        d = latest_status(probe, "inputs") or {}
        return d.get("_level") == OK and d["_message"] == "ok"
    wait_for(fresh, 20, "OK once both inputs arrive")
    assert node.engine.stats.drops() == {}


def test_frames_without_pose_warn_naming_the_lag_and_the_parameter():
    from airloop_ros.loop_node.diagnostics import without_pose_warning
    from airloop_ros.settings import NodeConfig, defaults

    p = NodeConfig.from_params(defaults()).odom
    assert without_pose_warning({"frames_processed": 10, "frames_without_pose": 10}, {}, p) == ""  # too few yet
    assert without_pose_warning({"frames_processed": 100, "frames_without_pose": 20}, {}, p) == ""  # 20 %: fine
    lagging = without_pose_warning({"frames_processed": 100, "frames_without_pose": 60}, {"odom_lag_s": p.wait_s + 0.3}, p)
    assert lagging.startswith("60 of 100 frames without pose") and "raise odom.wait_s" in lagging
    apart = without_pose_warning({"frames_processed": 100, "frames_without_pose": 60}, {"odom_lag_s": 0.0}, p)
    assert "odom.tolerance_s" in apart and "odom.wait_s" not in apart


def test_odometry_arriving_0_4_s_after_its_image_loses_no_pose_with_the_defaults():
    """A VIO front end's odometry comes a few hundred ms after the image it belongs to: each frame
    waits for it (odom.wait_s) and keeps its pose; the lag shows on the diagnostics."""
    import threading
    import time

    from airloop_ros.pipeline.engine import Engine
    from airloop_ros.testing import TINY, circle_route

    eng = Engine(dict(TINY, **{"verification.enabled": False, "training.enabled": False}))
    route = circle_route(8, 1.0, t0_s=10.0)
    eng.start()
    try:
        def late_odometry():
            for stamp, pose, _, _ in route:
                sent.wait()
                sent.clear()
                time.sleep(0.4)
                eng.submit_pose(int(round(stamp * 1e9)), pose)
                done.set()
        sent, done = threading.Event(), threading.Event()
        t = threading.Thread(target=late_odometry, daemon=True)
        t.start()
        for stamp, pose, k, v in route:
            done.clear()
            eng.submit_image(int(round(stamp * 1e9)), "cam", place_image(k, v, (60, 80)))
            sent.set()
            assert done.wait(10)
        t.join(10)
        wait_for(lambda: eng.stats.counts().get("frames_processed", 0) == len(route), 20, "every frame processed")
        c = eng.stats.counts()
        assert c.get("frames_without_pose", 0) <= 1   # the first frame: no odometry at all yet, nothing to wait for
        assert eng.stats.get("odom_lag_s") > 0.0
    finally:
        eng.stop(final_save=False)


def test_odometry_half_a_second_late_over_dds_loses_no_frame_with_the_default_wait(ros):
    """Images at 10 Hz, each frame's odometry 0.5 s after it (from the very first frame, as a VIO front end
    that starts late): with odom.wait_s at its default every frame keeps its pose, the first ones too."""
    import time

    from airloop_ros.settings import defaults
    from airloop_ros.testing import circle_route

    node = ros.airloop(odom__wait_s=defaults()["odom.wait_s"], training__enabled=False)
    probe = ros.probe()
    eng = node.engine
    wait_for(lambda: node.count_publishers("/odom") > 0 and node.count_publishers("/camera/image_raw") > 0, 20,
             "discovery")
    route = circle_route(10, 3.0, step_m=0.6, dt_s=0.1, t0_s=10.0)
    events = sorted([(0.1 * i, 0, r) for i, r in enumerate(route)] + [(0.1 * i + 0.5, 1, r) for i, r in enumerate(route)],
                    key=lambda e: (e[0], e[1]))
    t0 = time.monotonic()
    for due, kind, (stamp, pose, k, v) in events:
        time.sleep(max(0.0, t0 + due - time.monotonic()))   # pacing the publisher, not a wait for the node
        ns = int(round(stamp * 1e9))
        if kind == 0:
            probe.image(ns, place_image(k, v, (60, 80)))
        else:
            probe.odom(ns, pose)
    wait_for(lambda: eng.stats.counts().get("frames_processed", 0) == len(route), 30, "every frame processed")
    c = eng.stats.counts()
    assert c.get("frames_without_pose", 0) == 0, c
    assert eng.stats.get("odom_lag_s") > 0.3


def test_the_verification_status_counts_rejections_by_reason_and_the_shed_depth_registrations():
    from airloop_ros.loop_node.diagnostics import verification_status

    counts = {"verifications": 7, "verifications_accepted": 2, "verification_rejected.too_few_inliers": 4,
              "verification_rejected.low_overlap": 1, "verification_depth_shed": 3}
    st = verification_status("airloop", {"counts": counts}, {}, "")
    v = {kv.key: kv.value for kv in st.values}
    assert (v["tried"], v["accepted"], v["rejected"]) == ("7", "2", "5")
    assert v["verification_rejected.too_few_inliers"] == "4" and v["verification_rejected.low_overlap"] == "1"
    assert v["depth_shed"] == "3"
    assert {kv.key: kv.value for kv in verification_status("airloop", {"counts": {}}, {}, "").values}["depth_shed"] == "0"
