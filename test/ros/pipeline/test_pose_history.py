"""Odometry history: interpolation at stamps, tolerance, rejections, restarts, bounds."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from airloop_ros.pipeline.pose_history import REASONS, PoseHistory, PoseRejected


def yaw_pose(x, y, yaw_deg):
    h = math.radians(yaw_deg) / 2
    return np.array([x, y, 0.0, 0.0, 0.0, math.sin(h), math.cos(h)])


def test_interpolates_position_linearly_and_yaw_by_slerp():
    h = PoseHistory(tolerance_s=0.05)
    h.add(10.0, yaw_pose(0, 0, 0))
    h.add(11.0, yaw_pose(2, 4, 90))
    r = h.lookup(10.25)
    assert r.status == "interpolated"
    np.testing.assert_allclose(r.pose[:3], [0.5, 1.0, 0.0])
    # slerp at u = 0.25 of a 90 deg yaw turn is a 22.5 deg yaw.
    np.testing.assert_allclose(r.pose[3:], yaw_pose(0, 0, 22.5)[3:], atol=1e-12)
    # exact sample stamps return the samples
    np.testing.assert_allclose(h.lookup(11.0).pose, yaw_pose(2, 4, 90))


def test_tolerance_at_the_ends():
    h = PoseHistory(tolerance_s=0.1)
    h.add(1.0, yaw_pose(1, 0, 0))
    h.add(2.0, yaw_pose(2, 0, 0))
    assert h.lookup(2.05).status == "nearest"
    np.testing.assert_allclose(h.lookup(2.05).pose[:3], [2, 0, 0])
    assert h.lookup(0.95).status == "nearest"
    np.testing.assert_allclose(h.lookup(0.95).pose[:3], [1, 0, 0])
    assert h.lookup(2.2).status == "pending" and h.lookup(2.2).pose is None
    assert h.lookup(0.8).status == "no_pose" and h.lookup(0.8).pose is None
    assert PoseHistory().lookup(1.0).status == "no_pose"


def test_gap_in_odometry_is_not_bridged():
    h = PoseHistory(tolerance_s=0.1, max_gap_s=0.5)
    h.add(0.0, yaw_pose(0, 0, 0))
    h.add(3.0, yaw_pose(30, 0, 0))
    assert h.lookup(1.5).status == "gap"
    r = h.lookup(0.05)  # close to a sample on either side of the dropout still works
    assert r.status == "nearest"
    np.testing.assert_allclose(r.pose[:3], [0, 0, 0])
    np.testing.assert_allclose(h.lookup(2.95).pose[:3], [30, 0, 0])


@pytest.mark.parametrize(
    "pose, reason",
    [
        ([np.nan, 0, 0, 0, 0, 0, 1], "pose_non_finite"),
        ([0, np.inf, 0, 0, 0, 0, 1], "pose_non_finite"),
        ([0, 0, 0, 0, 0, np.nan, 1], "pose_non_finite"),
        ([0, 0, 0, 0, 0, 0, 0], "pose_bad_quaternion"),
        ([0, 0, 0, 0, 0, 0, 1.5], "pose_bad_quaternion"),
        ([0, 0, 0, 0.5, 0.5, 0.5, 0.9], "pose_bad_quaternion"),  # |q| = 1.28
    ],
)
def test_bad_poses_are_rejected(pose, reason):
    h = PoseHistory(quat_tolerance=0.01)
    with pytest.raises(PoseRejected) as ei:
        h.add(1.0, pose)
    assert ei.value.reason == reason and reason in REASONS
    assert len(h) == 0


def test_small_quaternion_deviation_is_normalised():
    h = PoseHistory(quat_tolerance=0.01)
    h.add(1.0, [0, 0, 0, 0, 0, 0, 1.005])
    stored = h.lookup(1.0).pose
    assert abs(np.linalg.norm(stored[3:]) - 1.0) < 1e-12


def test_bad_stamp_and_shape():
    h = PoseHistory()
    with pytest.raises(PoseRejected) as ei:
        h.add(float("nan"), yaw_pose(0, 0, 0))
    assert ei.value.reason == "pose_bad_stamp"
    with pytest.raises(ValueError, match="shape"):
        h.add(1.0, [0, 0, 0, 1])


def test_time_backwards_rejected_but_large_jump_resets():
    h = PoseHistory(reset_backward_jump_s=5.0)
    h.add(100.0, yaw_pose(0, 0, 0))
    h.add(101.0, yaw_pose(1, 0, 0))
    for t in (101.0, 100.5):  # equal and older
        with pytest.raises(PoseRejected) as ei:
            h.add(t, yaw_pose(9, 9, 0))
        assert ei.value.reason == "pose_time_backwards"
    assert len(h) == 2
    assert h.add(10.0, yaw_pose(5, 0, 0)) is True  # replayed from the start: a restart
    assert len(h) == 1 and h.resets == 1
    np.testing.assert_allclose(h.lookup(10.0).pose[:3], [5, 0, 0])
    h2 = PoseHistory(reset_backward_jump_s=0.0)  # reset disabled: any backward step is refused
    h2.add(100.0, yaw_pose(0, 0, 0))
    with pytest.raises(PoseRejected):
        h2.add(1.0, yaw_pose(0, 0, 0))


def test_bounded_size_drops_oldest():
    h = PoseHistory(max_samples=5)
    for i in range(12):
        h.add(float(i), yaw_pose(i, 0, 0))
    assert len(h) == 5
    assert h.lookup(6.5).status == "no_pose"  # fell out of the ring (t0 = 7)
    np.testing.assert_allclose(h.lookup(9.5).pose[:3], [9.5, 0, 0])


def test_wait_until_is_woken_by_add():
    h = PoseHistory()
    h.add(1.0, yaw_pose(0, 0, 0))
    assert h.wait_until(1.0, 0.0) is True
    assert h.wait_until(2.0, 0.0) is False
    started = threading.Event()

    def producer():
        started.set()
        h.add(2.5, yaw_pose(1, 0, 0))

    t = threading.Thread(target=producer)
    t.start()
    started.wait(5)
    assert h.wait_until(2.0, 10.0) is True
    t.join(5)


def test_constructor_validation():
    with pytest.raises(ValueError, match="max_samples"):
        PoseHistory(max_samples=1)
    with pytest.raises(ValueError, match="tolerance_s"):
        PoseHistory(tolerance_s=-1)
    with pytest.raises(ValueError, match="max_gap_s"):
        PoseHistory(max_gap_s=float("nan"))


def odom_cov(scale):
    """A symmetric PSD 6x6 with a position/yaw cross term, scaled (odometry's growing covariance)."""
    c = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    c[0, 5] = c[5, 0] = 0.002
    return scale * c


def test_covariance_is_interpolated_with_the_pose_or_taken_from_the_nearest_sample():
    h = PoseHistory(tolerance_s=0.1, max_gap_s=1.0)
    h.add(10.0, yaw_pose(0, 0, 0), odom_cov(1.0).reshape(36))  # ROS order, row-major 36
    h.add(11.0, yaw_pose(2, 0, 0), odom_cov(3.0))  # 6x6 taken too
    r = h.lookup(10.25)
    assert r.status == "interpolated"
    np.testing.assert_allclose(r.covariance, odom_cov(1.5))  # same weight as the position
    np.testing.assert_allclose(h.lookup(11.0).covariance, odom_cov(3.0))
    np.testing.assert_allclose(h.lookup(11.05).covariance, odom_cov(3.0))  # nearest
    np.testing.assert_allclose(h.lookup(9.95).covariance, odom_cov(1.0))
    # a copy: the caller cannot change the history
    r.covariance[:] = 0
    np.testing.assert_allclose(h.lookup(10.25).covariance, odom_cov(1.5))
    assert h.lookup(12.0).covariance is None  # no pose, no covariance


def test_samples_without_covariance_look_up_without_one():
    h = PoseHistory()
    h.add(1.0, yaw_pose(0, 0, 0))  # PoseStamped odometry: no covariance
    h.add(2.0, yaw_pose(1, 0, 0), odom_cov(1.0))
    assert h.lookup(1.0).covariance is None
    assert h.lookup(1.5).pose is not None and h.lookup(1.5).covariance is None
    np.testing.assert_allclose(h.lookup(2.0).covariance, odom_cov(1.0))
    # all zero ("unknown" in ROS) passes through as it is
    h.add(3.0, yaw_pose(2, 0, 0), np.zeros(36))
    np.testing.assert_array_equal(h.lookup(3.0).covariance, np.zeros((6, 6)))


@pytest.mark.parametrize("cov, match", [
    (np.zeros(35), "35 values"),
    (np.r_[np.nan, np.zeros(35)], "NaN"),
    (-odom_cov(1.0), "negative variance"),
    (np.triu(odom_cov(1.0) + 0.001), "not symmetric"),
])
def test_bad_covariances_are_refused_with_their_reason(cov, match):
    h = PoseHistory()
    with pytest.raises(PoseRejected, match=match) as e:
        h.add(1.0, yaw_pose(0, 0, 0), cov)
    assert e.value.reason == "pose_bad_covariance" and e.value.reason in REASONS
    assert len(h) == 0
