"""Verification in the node over real DDS: depth + CameraInfo in, verified candidates with the body-frame
ground-truth pose out, keyframes published, bad depth / CameraInfo counted, backend poses relabel memory."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Path  # noqa: E402

from airloop_core.geometry import quat_normalize, relative_pose  # noqa: E402
from airloop_ros.testing import latest_status, wait_for  # noqa: E402
from airloop_ros.testing.sensors import Sensors, ns  # noqa: E402
from airloop_ros.testing.sensors import drive_frames as drive  # noqa: E402
from airloop_ros.testing.sensors import verifying_params as node_params  # noqa: E402
from bags_tools.synth import world  # noqa: E402

N = 90


@pytest.fixture(scope="module")
def city():
    return list(world.generate(7, ["city"], N))


def test_verified_candidates_carry_the_ground_truth_body_pose_and_keyframes_are_published(ros, city):
    node = ros.airloop(**node_params())
    eng = node.engine
    probe = ros.probe()
    s = Sensors(probe, node)
    # bad CameraInfo first: counted, nothing verified with it
    s.camera_info(np.zeros((3, 3)))
    wait_for(lambda: eng.stats.drops().get("camera_info_invalid", 0) == 1, 20, "zero-focal CameraInfo counted")
    s.camera_info(city[0].K)
    wait_for(lambda: eng.verifier._camera is not None, 20, "CameraInfo taken")
    # depth of the wrong encoding, and depth without a colour image: counted, the node goes on
    s.depth_image(ns(city[0]) - 10**9, np.zeros((120, 160), np.uint8), encoding="8UC1")
    wait_for(lambda: eng.stats.drops().get("depth_encoding", 0) == 1, 20, "wrong depth encoding counted")
    drive(s, eng, city)
    got = probe.got(probe.candidates)
    n = eng.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == n > 0, 20, "verified candidates delivered")
    got = probe.got(probe.candidates)
    by_stamp = {ns(r): r for r in city}
    for c in got:
        assert c.verified
        q = c.query_stamp.sec * 10**9 + c.query_stamp.nanosec
        m = c.match_stamp.sec * 10**9 + c.match_stamp.nanosec
        gt = relative_pose(by_stamp[m].pose, by_stamp[q].pose)
        p, o = c.relative_pose_match_query.position, c.relative_pose_match_query.orientation
        assert np.linalg.norm([p.x - gt[0], p.y - gt[1], p.z - gt[2]]) < 0.5
        dq = abs(float(np.dot(quat_normalize([o.x, o.y, o.z, o.w]), quat_normalize(gt[3:]))))
        assert np.degrees(2 * np.arccos(min(1.0, dq))) < 5.0
        cov = np.array(c.covariance).reshape(6, 6)
        assert np.all(np.linalg.eigvalsh((cov + cov.T) / 2) > 0) and np.diag(cov)[0] < 1.0  # metric: rgbd
    # one Keyframe per keyframe: id, stamp, environment and the odometry pose at the stamp
    k = eng.stats.counts()["keyframes"]
    wait_for(lambda: len(s.keyframes) == k, 20, "keyframes delivered")
    for kf in s.keyframes:
        r = by_stamp[kf.header.stamp.sec * 10**9 + kf.header.stamp.nanosec]
        pp = kf.pose.pose.position
        np.testing.assert_allclose([pp.x, pp.y, pp.z], r.pose[:3], atol=1e-6)
        assert kf.header.frame_id == "odom" and kf.environment == "default"
    assert [kf.keyframe_id for kf in s.keyframes] == sorted(kf.keyframe_id for kf in s.keyframes)
    st = latest_status(probe, "verification")
    wait_for(lambda: (latest_status(probe, "verification") or {}).get("accepted") == str(
        eng.stats.counts()["verifications_accepted"]), 20, "verification diagnostics")
    st = latest_status(probe, "verification")
    assert int(st["tried"]) >= int(st["accepted"]) > 0 and float(st["time_median_ms"]) > 0
    assert all(eng.alive().values())


def test_without_depth_the_node_verifies_monocularly(ros, city):
    node = ros.airloop(**node_params(verification__required=False))
    eng = node.engine
    probe = ros.probe()
    s = Sensors(probe, node)
    s.camera_info(city[0].K)
    wait_for(lambda: eng.verifier._camera is not None, 20, "CameraInfo taken")
    drive(s, eng, city[:80], depth=False)
    c = eng.stats.counts()
    assert c.get("verification_mode.mono", 0) > 0 and "verification_mode.rgbd" not in c
    n = c.get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == n > 0, 20, "candidates delivered")
    verified = [x for x in probe.got(probe.candidates) if x.verified]
    assert verified, "some monocular verification accepted"
    for x in verified:
        assert min(np.diag(np.array(x.covariance).reshape(6, 6))[:3]) >= 1e3  # scale unknown: says so
    for x in probe.got(probe.candidates):
        if not x.verified:
            assert all(v == 0.0 for v in x.covariance) and x.relative_pose_match_query.orientation.w == 1.0


def test_backend_path_relabels_the_memory(ros, city):
    node = ros.airloop(**node_params(training__enabled=True, training__min_frames=100000,
                                     verification__enabled=False, labels__pose_source="backend"))
    eng = node.engine
    probe = ros.probe()
    s = Sensors(probe, node, verifying=False)
    wait_for(lambda: s.path.get_subscription_count() > 0, 20, "path subscription")
    drive_plain = city[:20]
    for r in drive_plain:
        before = eng.stats.counts().get("frames_processed", 0)
        probe.odom(ns(r), r.pose)
        probe.image(ns(r), r.image)
        wait_for(lambda: eng.stats.counts().get("frames_processed", 0) > before, 20, "frame processed")
    # keyframes with a pose go to the memory (the first image may beat its odometry over DDS)
    k = sum(eng.db.record(i).pose is not None for i in eng.db.ids())
    wait_for(lambda: eng.stats.counts().get("memory_pushes", 0) == k > 10, 20, "keyframes in memory")
    # the backend's optimised keyframes: shifted 3 m along x; plus a stamp of no keyframe
    path = Path()
    path.header.frame_id = "map"
    shifted = {}
    for kid in eng.db.ids():
        rec = eng.db.record(kid)
        if rec.pose is None:
            continue
        ps = PoseStamped()
        ps.header.stamp = probe.stamp(rec.stamp_ns)
        p = rec.pose.copy()
        p[0] += 3.0
        shifted[kid] = p
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in p[:3])
        o = ps.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in p[3:])
        path.poses.append(ps)
    unknown = PoseStamped()
    unknown.header.stamp = probe.stamp(1)
    unknown.pose.orientation.w = 1.0
    path.poses.append(unknown)
    s.path.publish(path)
    wait_for(lambda: eng.stats.counts().get("backend_pose_updates", 0) == k, 20, "memory relabelled")
    mem = eng.trainer.learner.memory
    for kid, p in shifted.items():
        np.testing.assert_allclose(mem.meta(mem.slot_of(kid)).pose[:3], p[:3], atol=1e-9)
    # keyframes pushed later get the backend's correction (map <- odom: +3 m in x)
    r = city[25]
    before = eng.stats.counts().get("memory_pushes", 0)
    probe.odom(ns(r), r.pose)
    probe.image(ns(r), r.image)
    wait_for(lambda: eng.stats.counts().get("memory_pushes", 0) > before, 20, "next keyframe in memory")
    newest = max(int(i) for i in mem.ids)
    np.testing.assert_allclose(mem.meta(mem.slot_of(newest)).pose[0], r.pose[0] + 3.0, atol=1e-6)
    assert all(eng.alive().values())
