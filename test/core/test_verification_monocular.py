"""Essential matrix + recoverPose: rotation and translation direction, covariance that says 'no scale'."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from airloop_core.geometry import pose_to_matrix, relative_pose
from airloop_core.verification.features import FeatureExtractor
from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA as B
from airloop_core.verification.matching import match_features
from airloop_core.verification.monocular import sampson_errors, solve_essential
from airloop_core.verification.rgbd import backproject, project
from bags_tools.synth import world

K = np.array([[80.0, 0.0, 79.5], [0.0, 80.0, 59.5], [0.0, 0.0, 1.0]])


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _rot_err(Ra, Rb):
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(Ra.T @ Rb)[0])))


def _two_views(rng, n, T_m_q):
    uv = rng.uniform([5, 5], [155, 115], size=(n, 2))
    Xq = backproject(uv, rng.uniform(3.0, 30.0, n), K)
    Xm = Xq @ T_m_q[:3, :3].T + T_m_q[:3, 3]
    keep = Xm[:, 2] > 0.5
    return project(Xm[keep], K), uv[keep]


T_MQ = np.eye(4)
T_MQ[:3, :3] = cv2.Rodrigues(np.array([[0.01], [-0.25], [0.02]]))[0]
T_MQ[:3, 3] = [0.8, 0.05, 1.5]


def test_rotation_and_translation_direction_of_a_noisy_scene_with_outliers():
    rng = np.random.default_rng(0)
    x_m, x_q = _two_views(rng, 200, T_MQ)
    x_q = x_q + rng.normal(scale=0.3, size=x_q.shape)
    x_q[:40] = rng.uniform([0, 0], [160, 120], size=(40, 2))
    est = solve_essential(x_m, x_q, K, threshold_px=1.0, translation_variance=1e4)
    assert _rot_err(est.T_a_b[:3, :3], T_MQ[:3, :3]) < 0.5
    assert abs(np.linalg.norm(est.T_a_b[:3, 3]) - 1.0) < 1e-9  # direction only
    assert _angle(est.T_a_b[:3, 3], T_MQ[:3, 3]) < 5.0
    assert not est.translation_known and est.inliers[:40].sum() <= 4
    cov = est.covariance
    assert np.allclose(np.diag(cov)[:3], 1e4) and np.all(np.diag(cov)[3:] < 1e-3)
    assert np.linalg.eigvalsh(cov).min() > 0
    assert np.sqrt(np.mean(sampson_errors(T_MQ[:3, :3], T_MQ[:3, 3], x_m[40:], x_q[40:], K) ** 2)) < 0.5


def test_rotation_covariance_shrinks_with_more_inliers():
    rng = np.random.default_rng(1)
    x_m, x_q = _two_views(rng, 300, T_MQ)
    x_q = x_q + rng.normal(scale=0.5, size=x_q.shape)
    many = solve_essential(x_m, x_q, K, threshold_px=2.0)
    few = solve_essential(x_m[:30], x_q[:30], K, threshold_px=2.0)
    assert np.trace(few.covariance[3:, 3:]) > 2 * np.trace(many.covariance[3:, 3:])


def test_too_few_points_give_none():
    rng = np.random.default_rng(2)
    x_m, x_q = _two_views(rng, 7, T_MQ)
    assert solve_essential(x_m, x_q, K) is None


@pytest.mark.parametrize("step", [1, 2])  # the camera moves ~0.7 m per frame
def test_real_frames_moving_forward(step):
    env = world.SynthEnvironment(1, "city", 500)
    ext = FeatureExtractor()
    results = []
    for m in (60, 200, 330):
        q = m + step
        fm, fq = ext.extract(env.render(m)[0]), ext.extract(env.render(q)[0])
        iq, im = match_features(fq, fm)
        est = solve_essential(fm.keypoints[im], fq.keypoints[iq], env.K)
        if est is None or est.n_inliers < 20:
            continue
        T_cam = np.linalg.inv(B) @ pose_to_matrix(relative_pose(env.camera_poses[m], env.camera_poses[q])) @ B
        results.append((_rot_err(est.T_a_b[:3, :3], T_cam[:3, :3]), _angle(est.T_a_b[:3, 3], T_cam[:3, 3])))
    assert len(results) >= 2
    for rot_err, dir_err in results:
        assert rot_err < 3.0 and dir_err < 25.0, results


def test_without_parallax_the_rotation_is_fitted_alone_and_translation_left_unknown():
    rng = np.random.default_rng(4)
    T = T_MQ.copy()
    T[:3, 3] = [0.01, 0.0, 0.02]  # a revisit from the same spot: no usable baseline
    x_m, x_q = _two_views(rng, 150, T)
    x_q = x_q + rng.normal(scale=0.3, size=x_q.shape)
    est = solve_essential(x_m, x_q, K, threshold_px=1.0)
    assert _rot_err(est.T_a_b[:3, :3], T[:3, :3]) < 0.3
    assert np.all(est.T_a_b[:3, 3] == 0) and not est.translation_known
    assert est.n_inliers > 120 and np.linalg.eigvalsh(est.covariance).min() > 0
