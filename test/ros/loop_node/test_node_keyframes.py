"""The node's ~/keyframes over real DDS: a keyframe without an odometry pose is not published (counted),
and a published one carries the odometry's pose and its covariance (nav_msgs/Odometry) at its stamp."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.msg import Keyframe  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from airloop_ros.testing import latest_status, wait_for, wait_matched, wait_settled  # noqa: E402
from airloop_ros.testing.synthetic import place_image  # noqa: E402

RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
NS = 1_000_000_000


def odom_cov(t: float) -> np.ndarray:
    """A drifting odometry's covariance: grows linearly with time, with a position/yaw cross term."""
    c = np.diag([0.01, 0.02, 0.005, 0.001, 0.001, 0.004])
    c[0, 5] = c[5, 0] = 0.001
    return (t - 9.0) * c


def pose_at(t: float) -> np.ndarray:
    return np.array([23.9 + 2.0 * (t - 10.0), 24.8, 1.2, 0.0, 0.0, 0.0, 1.0])


def odometry(probe, t: float) -> None:
    m = Odometry()
    m.header.stamp = probe.stamp(int(round(t * NS)))
    m.header.frame_id = "odom"
    p, q = pose_at(t), m.pose.pose.orientation
    m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z = (float(v) for v in p[:3])
    q.x, q.y, q.z, q.w = (float(v) for v in p[3:])
    m.pose.covariance = [float(v) for v in odom_cov(t).reshape(36)]
    probe.pub_odom.publish(m)


def test_keyframes_without_pose_are_not_published_and_published_ones_carry_the_odometry_covariance(ros):
    node = ros.airloop()
    eng = node.engine
    probe = ros.probe()
    got = []
    probe.create_subscription(Keyframe, "/airloop_node/keyframes", got.append, RELIABLE)
    wait_matched(node, probe)
    wait_for(lambda: node.pub_keyframes.get_subscription_count() >= 1, 20, "keyframes subscriber matched")

    # The camera's first image before any odometry: a keyframe with no pose to give a backend.
    probe.image(5 * NS, place_image(0, 0, (60, 80)))
    wait_for(lambda: eng.stats.counts().get("frames_processed", 0) == 1, 20, "pose-less frame processed")
    assert eng.stats.counts()["keyframes"] == 1
    assert eng.stats.counts().get("keyframes_without_pose") == 1

    # Odometry every 0.5 s, then images half-way between samples (1 m apart: each a keyframe).
    odom_stamps = [10.0 + 0.5 * i for i in range(9)]
    for t in odom_stamps:
        odometry(probe, t)
    wait_for(lambda: eng.stats.counts().get("odom", 0) == len(odom_stamps), 20, "odometry taken")
    image_stamps = [t + 0.25 for t in odom_stamps[:-1]]
    for i, t in enumerate(image_stamps):
        probe.image(int(round(t * NS)), place_image(i + 1, 0, (60, 80)))
        wait_for(lambda: eng.stats.counts().get("images", 0) == i + 2, 20, f"image at {t}")
    wait_settled(eng)
    assert eng.stats.counts()["keyframes"] == 1 + len(image_stamps)
    wait_for(lambda: len(got) == len(image_stamps), 20, "keyframes delivered")

    by_stamp = {kf.header.stamp.sec * NS + kf.header.stamp.nanosec: kf for kf in got}
    assert 5 * NS not in by_stamp  # the pose-less keyframe stayed off the backend's topic
    assert [kf.keyframe_id for kf in got] == list(range(1, 1 + len(image_stamps)))
    for t in image_stamps:
        kf = by_stamp[int(round(t * NS))]
        p, o = kf.pose.pose.position, kf.pose.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z, o.x, o.y, o.z, o.w], pose_at(t), atol=1e-9)
        # interpolated linearly between the two samples around the stamp, ROS order, row-major
        np.testing.assert_allclose(np.asarray(kf.pose.covariance).reshape(6, 6), odom_cov(t), rtol=1e-9)
        assert kf.header.frame_id == "odom"
    assert eng.stats.counts()["keyframes_without_pose"] == 1 and eng.stats.drops() == {}
    wait_for(lambda: (latest_status(probe, "inputs") or {}).get("keyframes_without_pose") == "1", 20,
             "diagnostics count the unpublished keyframe")
    assert all(eng.alive().values())
