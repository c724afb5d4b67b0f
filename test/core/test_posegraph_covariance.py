"""Covariance checks and the ROS (x y z rx ry rz) <-> GTSAM (rx ry rz x y z) order."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.posegraph import InvalidCovariance, PoseGraph, check_covariance, gtsam_to_ros, ros_to_gtsam


def test_permutation_moves_blocks_and_cross_terms():
    ros = np.diag([1.0, 2, 3, 4, 5, 6])
    ros[0, 5] = ros[5, 0] = 0.5  # x <-> rot_z
    g = ros_to_gtsam(ros)
    np.testing.assert_array_equal(np.diag(g), [4, 5, 6, 1, 2, 3])
    assert g[2, 3] == g[3, 2] == 0.5  # rot_z is index 2, x index 3 in GTSAM's order
    np.testing.assert_array_equal(gtsam_to_ros(g), ros)


def test_the_graph_weighs_each_axis_by_the_right_variance():
    # Odometry: the second keyframe 1 m ahead, loose everywhere. A loop says 1.2 m and
    # is confident about x (variance 1e-6) but has no idea about rotation (variance 1):
    # x must follow the loop. Had the blocks been swapped, x would carry variance 1
    # and stay near the odometry's 1.0.
    g = PoseGraph(robust_kernel="none")
    g.add_keyframe(0, 0.0, [0, 0, 0, 0, 0, 0, 1], np.zeros(36))
    g.add_keyframe(1, 1.0, [1, 0, 0, 0, 0, 0, 1])  # odometry model: sigma ~ 0.06 m, ~0.6 deg
    yaw = np.deg2rad(10)
    loop_cov = np.diag([1e-6, 1e-6, 1e-6, 1.0, 1.0, 1.0])
    g.add_loop(1, 0, [1.2, 0, 0, 0, 0, np.sin(yaw / 2), np.cos(yaw / 2)], loop_cov)
    _, _, poses = g.trajectory()
    assert poses[1, 0] == pytest.approx(1.2, abs=1e-3)
    assert abs(2 * np.arctan2(poses[1, 5], poses[1, 6])) < np.deg2rad(1)  # rotation from odometry
    marg = g.marginal_covariance(1)
    assert marg[0, 0] < 2e-6 and marg[5, 5] > 1e-5  # ROS order back out


@pytest.mark.parametrize("cov, reason", [
    (np.zeros((6, 6)), "covariance_not_positive_definite"),
    (np.diag([1.0, 1, 1, 1, 1, -1e-3]), "covariance_not_positive_definite"),
    (np.full((6, 6), np.nan), "covariance_non_finite"),
    (np.eye(6) + np.triu(np.ones((6, 6)), 1), "covariance_not_symmetric"),
    (np.eye(5), "covariance_shape"),
])
def test_bad_covariances_are_named(cov, reason):
    with pytest.raises(InvalidCovariance, match="loop cov") as e:
        check_covariance(cov, "loop cov")
    assert e.value.reason == reason


def test_row_major_36_values_are_accepted():
    c = np.diag([1.0, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(check_covariance(c.ravel()), c)
