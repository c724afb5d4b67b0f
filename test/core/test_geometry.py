"""Tests for airloop_core.geometry against hand-worked values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core import geometry as g


def yaw_quat(deg: float) -> np.ndarray:
    """Quaternion of a pure rotation about z by ``deg`` degrees."""
    h = math.radians(deg) / 2
    return np.array([0.0, 0.0, math.sin(h), math.cos(h)])


def axis_quat(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    h = math.radians(deg) / 2
    return np.r_[a * math.sin(h), math.cos(h)]


def test_quat_normalize_and_errors():
    np.testing.assert_allclose(g.quat_normalize([0, 0, 0, 2.0]), [0, 0, 0, 1])
    np.testing.assert_allclose(g.quat_normalize([[1, 1, 1, 1]]), [[0.5, 0.5, 0.5, 0.5]])
    with pytest.raises(ValueError, match="zero norm"):
        g.quat_normalize([0, 0, 0, 0])
    with pytest.raises(ValueError, match="NaN"):
        g.quat_normalize([0, 0, np.nan, 1])
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        g.quat_normalize([0, 0, 1])


@pytest.mark.parametrize("deg", [0.0, 30.0, 90.0, -45.0, 179.0, -179.0])
def test_yaw_of_known_quaternions(deg):
    assert g.yaw_from_quat(yaw_quat(deg)) == pytest.approx(math.radians(deg), abs=1e-12)


def test_yaw_vectorised_and_ignores_pitch_roll_order():
    q = np.stack([yaw_quat(10.0), yaw_quat(-120.0)])
    np.testing.assert_allclose(g.yaw_from_quat(q), np.radians([10.0, -120.0]))
    # yaw 40 deg followed (body frame) by a pitch of 20 deg: ZYX yaw stays 40 deg
    q = g.quat_multiply(yaw_quat(40.0), axis_quat([0, 1, 0], 20.0))
    assert g.yaw_from_quat(q) == pytest.approx(math.radians(40.0))
    # 180 deg about z: yaw is pi (or -pi)
    assert abs(g.yaw_from_quat(yaw_quat(180.0))) == pytest.approx(math.pi)


def test_wrap_angle_deg():
    assert g.wrap_angle_deg(179.0 - (-179.0)) == pytest.approx(-2.0)
    assert abs(g.wrap_angle_deg(179.0 - (-179.0))) == pytest.approx(2.0)
    assert g.wrap_angle_deg(180.0) == -180.0
    assert g.wrap_angle_deg(-180.0) == -180.0
    assert g.wrap_angle_deg(540.0) == -180.0
    assert g.wrap_angle_deg(-190.0) == pytest.approx(170.0)
    out = g.wrap_angle_deg(np.array([359.0, -359.0, 720.0, 45.0]))
    np.testing.assert_allclose(out, [-1.0, 1.0, 0.0, 45.0])
    tiny = g.wrap_angle_deg(-1e-14)  # mod rounding must not produce +180
    assert -180.0 <= tiny < 180.0


def test_slerp_midpoint_and_short_arc():
    mid = g.slerp(yaw_quat(0.0), yaw_quat(90.0), 0.5)
    np.testing.assert_allclose(mid, yaw_quat(45.0), atol=1e-12)
    # q and -q are the same rotation: slerp must take the short arc
    mid = g.slerp(yaw_quat(0.0), -yaw_quat(90.0), 0.5)
    assert g.yaw_from_quat(mid) == pytest.approx(math.radians(45.0))
    # ends and a vector of t
    out = g.slerp(yaw_quat(10.0), yaw_quat(70.0), np.array([0.0, 0.25, 1.0]))
    np.testing.assert_allclose(np.degrees(g.yaw_from_quat(out)), [10.0, 25.0, 70.0])
    # nearly identical quaternions (nlerp branch) stay unit and in between
    out = g.slerp(yaw_quat(1.0), yaw_quat(1.001), 0.5)
    assert np.linalg.norm(out) == pytest.approx(1.0)
    assert np.degrees(g.yaw_from_quat(out)) == pytest.approx(1.0005, abs=1e-9)


def test_interpolate_pose():
    times = np.array([0.0, 1.0, 3.0])
    poses = np.array(
        [
            np.r_[0, 0, 0, yaw_quat(0.0)],
            np.r_[2, 0, 0, yaw_quat(90.0)],
            np.r_[2, 4, 2, yaw_quat(90.0)],
        ]
    )
    p = g.interpolate_pose(0.5, times, poses)
    np.testing.assert_allclose(p[:3], [1, 0, 0])
    np.testing.assert_allclose(p[3:], yaw_quat(45.0), atol=1e-12)
    p = g.interpolate_pose(2.5, times, poses)
    np.testing.assert_allclose(p[:3], [2, 3, 1.5])
    np.testing.assert_allclose(g.interpolate_pose(3.0, times, poses), poses[2])
    np.testing.assert_allclose(g.interpolate_pose(1.0, times, poses), poses[1])
    with pytest.raises(ValueError, match="outside"):
        g.interpolate_pose(3.5, times, poses)
    with pytest.raises(ValueError, match="increasing"):
        g.interpolate_pose(0.5, np.array([0.0, 0.0, 1.0]), poses)
    with pytest.raises(ValueError, match=r"\(3, 7\)"):
        g.interpolate_pose(0.5, times, poses[:, :6])


def test_pose_matrix_round_trip_and_hand_value():
    pose = np.r_[1.0, 2.0, 3.0, yaw_quat(90.0)]
    T = g.pose_to_matrix(pose)
    # 90 deg about z maps body x to world y
    np.testing.assert_allclose(T @ [1, 0, 0, 1], [1, 3, 3, 1], atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_pose(T), pose, atol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = g.quat_normalize(rng.normal(size=4))
        q = q if q[3] >= 0 else -q
        p = np.r_[rng.normal(size=3), q]
        np.testing.assert_allclose(g.matrix_to_pose(g.pose_to_matrix(p)), p, atol=1e-10)
    # rotations of 180 deg exercise the non-trace pivots
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1]):
        p = np.r_[0, 0, 0, axis_quat(axis, 180.0)]
        np.testing.assert_allclose(g.pose_to_matrix(g.matrix_to_pose(g.pose_to_matrix(p))), g.pose_to_matrix(p), atol=1e-12)
    with pytest.raises(ValueError, match="4x4"):
        g.matrix_to_pose(np.eye(3))


def test_relative_pose_round_trip_and_hand_value():
    a = np.r_[1.0, 1.0, 0.0, yaw_quat(90.0)]
    b = np.r_[1.0, 3.0, 0.0, yaw_quat(180.0)]
    rel = g.relative_pose(a, b)
    # b is 2 m along a's x axis (world +y) and turned 90 deg further
    np.testing.assert_allclose(rel[:3], [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rel[3:], yaw_quat(90.0), atol=1e-12)
    rng = np.random.default_rng(7)
    for _ in range(20):
        pa = np.r_[rng.normal(size=3), rng.normal(size=4)]
        pb = np.r_[rng.normal(size=3), rng.normal(size=4)]
        r = g.relative_pose(pa, pb)
        np.testing.assert_allclose(g.pose_to_matrix(pa) @ g.pose_to_matrix(r), g.pose_to_matrix(pb), atol=1e-10)
        np.testing.assert_allclose(g.pose_to_matrix(g.relative_pose(pb, pa)), np.linalg.inv(g.pose_to_matrix(r)), atol=1e-10)
    with pytest.raises(ValueError, match="pose_b"):
        g.relative_pose(a, b[:6])
    with pytest.raises(ValueError, match="NaN"):
        g.relative_pose(np.r_[np.nan, a[1:]], b)


def test_wrap_angle_rad_matches_degrees():
    assert g.wrap_angle_rad(math.pi) == -math.pi
    assert g.wrap_angle_rad(3 * math.pi) == pytest.approx(-math.pi)
    x = np.radians([359.0, -359.0, 720.0, 45.0, -190.0])
    np.testing.assert_allclose(g.wrap_angle_rad(x), np.radians(g.wrap_angle_deg(np.degrees(x))), atol=1e-12)
    assert -math.pi <= g.wrap_angle_rad(-1e-17) < math.pi


@pytest.mark.parametrize("pose, reason, msg", [
    (np.zeros(6), "pose_shape", r"odom must have shape \(7,\)"),
    ([0, np.nan, 0, 0, 0, 0, 1], "pose_non_finite", "odom contains NaN/inf"),
    ([0, 0, 0, 0, 0, 0, 0], "pose_bad_quaternion", "odom quaternion has zero norm"),
])
def test_as_pose_names_the_problem(pose, reason, msg):
    with pytest.raises(g.InvalidPose, match=msg) as ei:
        g.as_pose(pose, "odom")
    assert ei.value.reason == reason and reason in g.POSE_REASONS
    assert isinstance(ei.value, ValueError)


def test_as_pose_normalises_within_tolerance_only():
    p = g.as_pose([1, 2, 3, 0, 0, 0, 2.0])  # no tolerance: any non-zero quaternion is normalised
    np.testing.assert_array_equal(p, [1, 2, 3, 0, 0, 0, 1])
    np.testing.assert_allclose(g.as_pose([0, 0, 0, 0, 0, 0, 1.005], quat_tolerance=0.01)[3:], [0, 0, 0, 1])
    with pytest.raises(g.InvalidPose, match=r"\|q\|=1.500000") as ei:
        g.as_pose([0, 0, 0, 0, 0, 0, 1.5], quat_tolerance=0.01)
    assert ei.value.reason == "pose_bad_quaternion"
    src = np.array([0, 0, 0, 0, 0, 0, 1.0])
    assert g.as_pose(src) is not src  # a copy: callers may keep it


def test_as_pose_is_idempotent_bit_for_bit():
    q = g.quat_normalize([0.1, 0.2, 0.3, 0.9])
    p = np.r_[1.0, 2.0, 3.0, q]
    once = g.as_pose(p)
    assert once.tobytes() == g.as_pose(once).tobytes() == p.tobytes()


def test_rotation_angles_of_quaternions_and_matrices_agree():
    import math

    from airloop_core.geometry import matrix_rotation_angle_deg, quat_to_matrix, rotation_angle_deg
    rng = np.random.default_rng(3)
    for _ in range(20):
        q0, q1 = (q / np.linalg.norm(q) for q in rng.normal(size=(2, 4)))
        a = rotation_angle_deg(q0, q1)
        b = matrix_rotation_angle_deg(quat_to_matrix(q0).T @ quat_to_matrix(q1))
        assert 0.0 <= a <= 180.0 and a == pytest.approx(b, abs=1e-4)
    half = math.radians(30.0) / 2
    assert rotation_angle_deg([0, 0, 0, 1], [0, 0, math.sin(half), math.cos(half)]) == pytest.approx(30.0)
    assert rotation_angle_deg([0, 0, 0, 1], [0, 0, 0, -1]) == pytest.approx(0.0)   # q and -q: one rotation
    assert matrix_rotation_angle_deg(np.eye(3)) == 0.0
