"""Bad input, bursts, a stalled or crashing trainer: the node keeps running and says so in /diagnostics."""

from __future__ import annotations

import threading

import cv2
import numpy as np

from airloop_ros.testing import circle_route, drive, latest_status, place_image, wait_for, wait_matched, wait_settled


class RecordingLog:
    """Wraps the node's logger; keeps every warning text."""

    def __init__(self, inner):
        self.inner = inner
        self.warnings = []

    def warning(self, msg):
        self.warnings.append(msg)
        self.inner.warning(msg)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def images_seen(eng):
    return eng.stats.counts().get("images", 0)


def test_bad_messages_are_dropped_counted_and_warned_once(ros):
    logs = {}

    def hook(engine):
        logs["log"] = engine.log = RecordingLog(engine.log)

    # staleness off: this test reads the WARN that drops raise (test_node_diagnostics covers STALE)
    node = ros.airloop(training__enabled=False, keyframes__max_interval_s=0.5, diagnostics__stale_after_s=0.0,
                       engine_hook=hook)
    probe = ros.probe()
    eng = node.engine
    wait_for(lambda: node.count_publishers("/camera/image_raw") > 0, 20, "discovery")
    good = place_image(0, 0, (12, 16))
    bad = [
        dict(height=12, width=16, encoding="y10p", step=32, data=bytes(12 * 32)),  # unknown_encoding
        dict(height=0, width=16, encoding="rgb8", step=48, data=b""),  # zero_size
        dict(height=12, width=16, encoding="rgb8", step=40, data=bytes(12 * 40)),  # step_mismatch
        dict(height=12, width=16, encoding="rgb8", step=48, data=bytes(12 * 48 - 7)),  # truncated
        dict(height=12, width=16, encoding="rgb8", step=48, data=bytes(12 * 48 + 5)),  # size_mismatch
        dict(height=12, width=16, encoding="y10p", step=32, data=bytes(12 * 32)),  # unknown_encoding again
    ]
    for i, fields in enumerate(bad):
        n = images_seen(eng)
        from std_msgs.msg import Header
        probe.raw_image(header=Header(stamp=probe.stamp(10**9 * (i + 1))), **fields)
        wait_for(lambda: images_seen(eng) > n, 20, f"bad image {i}")
    # odometry: NaN, non-unit quaternion, then a sample that goes back in time
    ok = np.array([0, 0, 0, 0, 0, 0, 1.0])
    odom_seen = lambda: eng.stats.counts().get("odom", 0)  # noqa: E731
    for ns, pose in [(5 * 10**9, [np.nan, 0, 0, 0, 0, 0, 1]), (5 * 10**9, [0, 0, 0, 0, 0, 0, 2.0]),
                     (6 * 10**9, ok), (5 * 10**9, ok), (7 * 10**9, ok)]:
        n = odom_seen()
        probe.odom(ns, np.asarray(pose, dtype=float))
        wait_for(lambda: odom_seen() > n, 20, "odometry")
    # a good image, then one older than it (image time backwards), then another good one
    for ns in (6 * 10**9, 5_500_000_000, 7 * 10**9):
        n = images_seen(eng)
        probe.image(ns, good)
        wait_for(lambda: images_seen(eng) > n, 20, "image")
    wait_for(lambda: eng.stats.counts().get("keyframes", 0) == 2, 20, "good images still processed")

    expect = {"unknown_encoding": 2, "zero_size": 1, "step_mismatch": 1, "truncated": 1, "size_mismatch": 1,
              "pose_non_finite": 1, "pose_bad_quaternion": 1, "pose_time_backwards": 1,
              "image_time_backwards": 1}
    assert eng.stats.drops() == expect

    def diag_ok():
        d = latest_status(probe, "inputs")
        # a status published before the last image was counted is stale: wait for one after it
        return (d is not None and d.get("images") == str(len(bad) + 3)
                and all(d.get(f"dropped.{k}") == str(v) for k, v in expect.items()))
    wait_for(diag_ok, 10, "drops and all images in diagnostics")
    d = latest_status(probe, "inputs")
    assert d["_level"] == 1 and d["dropped_total"] == str(sum(expect.values()))  # WARN
    assert d["images"] == str(len(bad) + 3)
    warned = logs["log"].warnings
    for reason in expect:
        assert sum(f"({reason})" in w for w in warned) == 1, reason  # once per reason, not per message


def test_corrupt_compressed_dropped_and_valid_decoded(ros):
    # image_transport naming: the node reads <image.topic>/compressed, where the probe publishes
    node = ros.airloop(training__enabled=False, image__compressed=True, image__topic="/camera/image_raw",
                       keyframes__max_interval_s=0.5)
    probe = ros.probe()
    eng = node.engine
    wait_for(lambda: node.count_publishers("/camera/image_raw/compressed") > 0, 20, "discovery")
    from sensor_msgs.msg import CompressedImage
    ok, jpg = cv2.imencode(".jpg", place_image(3, 0, (60, 80)))
    msgs = [CompressedImage(format="jpeg", data=b"\xff\xd8\xff garbage"),
            CompressedImage(format="jpeg", data=b""),
            CompressedImage(format="jpeg", data=jpg.tobytes())]
    for i, m in enumerate(msgs):
        m.header.stamp = probe.stamp((i + 1) * 10**9)
        n = images_seen(eng)
        probe.pub_compressed.publish(m)
        wait_for(lambda: images_seen(eng) > n, 20, f"compressed {i}")
    wait_for(lambda: eng.stats.counts().get("keyframes", 0) == 1, 20, "the valid jpeg became a keyframe")
    assert eng.stats.drops() == {"corrupt_compressed": 1, "zero_size": 1}


def test_burst_while_worker_is_busy_drops_oldest_and_callbacks_stay_responsive(ros):
    release = threading.Event()
    entered = threading.Event()

    def hook(engine):
        embed = engine._embed

        def slow_embed(snap, frames):
            entered.set()
            release.wait(30)  # the worker is stuck on its first keyframe until the test lets go
            return embed(snap, frames)
        engine._embed = slow_embed

    node = ros.airloop(training__enabled=False, image__queue_size=3, keyframes__max_interval_s=0.5,
                       engine_hook=hook)
    probe = ros.probe()
    eng = node.engine
    wait_for(lambda: node.count_publishers("/camera/image_raw") > 0, 20, "discovery")
    img = place_image(1, 0, (60, 80))
    try:
        probe.image(10**9, img)
        wait_for(entered.is_set, 20, "worker busy")
        for i in range(10):  # callbacks keep taking messages while the worker is stuck
            n = images_seen(eng)
            probe.image((i + 2) * 10**9, img)
            probe.odom((i + 2) * 10**9, np.array([0, 0, 0, 0, 0, 0, 1.0]))
            wait_for(lambda: images_seen(eng) > n, 20, f"burst image {i}")
        assert eng.stats.drops() == {"image_queue_full": 7}  # 10 queued into 3 slots
    finally:
        release.set()
    wait_for(lambda: eng.stats.counts().get("keyframes", 0) == 4, 20, "the 3 newest frames processed")
    assert eng.stats.counts()["odom"] == 10
    ids = sorted(eng.db.record(i).stamp_ns // 10**9 for i in range(4))
    assert ids == [1, 9, 10, 11]  # the oldest waiting frames were the ones dropped


def test_training_stall_does_not_block_retrieval_and_training_progresses(ros):
    gate = threading.Event()
    stalled = threading.Event()

    def hook(engine):
        step = engine.learner.step
        calls = [0]

        def gated_step():
            out = step()
            if out is not None:
                calls[0] += 1
                if calls[0] == 3:
                    stalled.set()
                    gate.wait(60)  # the trainer hangs mid-run until released
            return out
        engine.learner.step = gated_step

    # neighbouring places (1 m apart) are positives, so the first lap already yields triplets
    node = ros.airloop(training__enabled=True, reembed__enabled=False, retrieval__min_similarity=-1.0,
                       labels__pos_dist_m=1.5, labels__neg_dist_m=4.0, engine_hook=hook)
    probe = ros.probe()
    eng = node.engine
    try:
        lap1 = circle_route(16, 1.0, t0_s=100.0)
        drive(probe, eng, lap1)
        wait_for(stalled.is_set, 60, "trainer in a (stalled) step")
        wait_settled(eng, what="first lap processed")
        k0 = eng.stats.counts().get("keyframes", 0)
        c0 = eng.stats.counts().get("candidates", 0)
        lap2 = circle_route(16, 1.0, t0_s=200.0)
        drive(probe, eng, [(t, p, k, 1) for t, p, k, _ in lap2])
        # while training hangs: every image taken, described, queried and published
        wait_for(lambda: eng.stats.counts().get("keyframes", 0) == k0 + 16, 20, "keyframes while stalled")
        wait_settled(eng, what="second lap processed")
        assert eng.stats.counts().get("candidates", 0) == c0 + 16
        assert eng.learner_version() == 3
    finally:
        gate.set()
    wait_for(lambda: eng.learner_version() >= 8, 60, "training resumed")

    def progressed():  # every keyframe of both laps in the memory, training past the stall
        d = latest_status(probe, "training") or {}
        return int(d.get("model_version", 0)) >= 4 and d.get("memory_fill") == "32"
    wait_for(progressed, 20, "diagnostics show training progress")
    d = latest_status(probe, "training")
    assert d["_level"] == 0 and int(d["steps"]) >= 4
    assert "loss.triplet" in d and "loss.rmas" in d and "loss.rkd" in d


def test_training_crash_reports_error_and_retrieval_keeps_last_model(ros):
    def hook(engine):
        step = engine.learner.step

        def failing_step():
            if engine.learner.version >= 4:
                raise RuntimeError("injected failure in the training step")
            return step()
        engine.learner.step = failing_step

    node = ros.airloop(training__enabled=True, reembed__enabled=False, retrieval__min_similarity=-1.0,
                       training__snapshot_every_steps=2, labels__pos_dist_m=1.5, labels__neg_dist_m=4.0,
                       engine_hook=hook)
    probe = ros.probe()
    eng = node.engine
    wait_matched(node, probe)
    drive(probe, eng, circle_route(16, 1.0, t0_s=100.0))
    wait_for(lambda: eng.training_error is not None, 60, "training failure")
    assert "injected failure" in eng.training_error and eng.learner_version() == 4
    wait_for(lambda: (latest_status(probe, "training") or {}).get("_level") == 2, 10, "ERROR in diagnostics")
    d = latest_status(probe, "training")
    assert "injected failure" in d["_message"] and "injected failure" in d["error"]
    # every candidate of the first lap delivered before counting the second lap's
    wait_settled(eng)
    wait_for(lambda: len(probe.got(probe.candidates)) == eng.stats.counts().get("candidates", 0), 20,
             "first-lap candidates delivered")
    before = len(probe.got(probe.candidates))
    drive(probe, eng, circle_route(16, 0.5, t0_s=300.0))
    wait_for(lambda: eng.stats.counts().get("keyframes", 0) == 24, 20, "keyframes after the crash")
    wait_for(lambda: len(probe.got(probe.candidates)) - before == 8, 20, "candidates after the crash")
    for c in probe.got(probe.candidates)[before:]:
        assert int(c.model_version) == 4  # last snapshot before the failure
    assert latest_status(probe, "retrieval")["_level"] == 0
