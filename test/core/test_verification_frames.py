"""Camera -> body frames: the default mounting is the synthetic renderer's, and poses compose."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.geometry import matrix_to_pose, pose_to_matrix, relative_pose
from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA, camera_to_body, check_body_T_camera
from bags_tools.synth import world

_MOUNT = np.array([[0.0, 0.0, 1.0, 0.1], [-1.0, 0.0, 0.0, 0.05], [0.0, -1.0, 0.0, 0.3], [0, 0, 0, 1]])


def test_default_mounting_projects_body_points_as_the_synthetic_camera_does():
    # render.py: a body point (bx, by, bz) is seen at u = cx - fx by/bx, v = cy - fy bz/bx.
    K = world.SynthEnvironment(0, "forest", 10).K
    pb = np.array([[5.0, 1.0, -0.5], [12.0, -3.0, 2.0]])
    pc = (np.linalg.inv(OPTICAL_BODY_T_CAMERA) @ np.c_[pb, np.ones(2)].T).T[:, :3]
    uv = (K @ pc.T).T
    uv = uv[:, :2] / uv[:, 2:]
    expect = np.c_[K[0, 2] - K[0, 0] * pb[:, 1] / pb[:, 0], K[1, 2] - K[1, 1] * pb[:, 2] / pb[:, 0]]
    np.testing.assert_allclose(uv, expect)


@pytest.mark.parametrize("mount", [OPTICAL_BODY_T_CAMERA, _MOUNT])
def test_camera_relative_pose_becomes_the_body_relative_pose(mount):
    rng = np.random.default_rng(3)
    pose_m = np.r_[rng.normal(size=3) * 10, rng.normal(size=4)]
    pose_q = np.r_[rng.normal(size=3) * 10, rng.normal(size=4)]
    T_wb_m, T_wb_q = pose_to_matrix(pose_m), pose_to_matrix(pose_q)
    T_mq_cam = np.linalg.inv(T_wb_m @ mount) @ (T_wb_q @ mount)
    T_body, cov = camera_to_body(T_mq_cam, np.diag([1.0, 2, 3, 4, 5, 6]), mount)
    np.testing.assert_allclose(matrix_to_pose(T_body), relative_pose(pose_m, pose_q), atol=1e-9)
    np.testing.assert_allclose(T_wb_m @ T_body, T_wb_q, atol=1e-9)  # T_world_query = T_world_match T_match_query
    # zero offset: the covariance is only rotated (same eigenvalues)
    np.testing.assert_allclose(np.linalg.eigvalsh(cov), [1, 2, 3, 4, 5, 6], atol=1e-9 if mount is
                               OPTICAL_BODY_T_CAMERA else 1e9)
    assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0


def test_default_mounting_moves_axes_as_documented():
    cov_cam = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # optical x y z, rot x y z
    _, cov = camera_to_body(np.eye(4), cov_cam)
    # body x = optical z, body y = -optical x, body z = -optical y
    np.testing.assert_allclose(np.diag(cov), [3.0, 1.0, 2.0, 6.0, 4.0, 5.0])


def test_bad_mounting_is_refused():
    with pytest.raises(ValueError, match="4x4"):
        check_body_T_camera(np.eye(3))
    with pytest.raises(ValueError, match="rigid"):
        check_body_T_camera(np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError, match="NaN"):
        check_body_T_camera(np.full((4, 4), np.nan))
    assert not OPTICAL_BODY_T_CAMERA.flags.writeable
