"""PnP (USAC MAGSAC++ + LM refinement): exact geometry, honest covariance, a real synthetic revisit."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from airloop_core.geometry import pose_to_matrix, relative_pose, wrap_angle_deg
from airloop_core.verification.features import FeatureExtractor
from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA as B
from airloop_core.verification.matching import match_features
from airloop_core.verification.rgbd import backproject, project, solve_pnp
from bags_tools.synth import world

K = np.array([[80.0, 0.0, 79.5], [0.0, 80.0, 59.5], [0.0, 0.0, 1.0]])


def _scene(rng, n, T_a_b):
    """3-D points in camera a, visible in camera b, and their pixels in b."""
    uv = rng.uniform([5, 5], [155, 115], size=(n, 2))
    Xb = backproject(uv, rng.uniform(2.0, 25.0, n), K)
    T_b_a = np.linalg.inv(T_a_b)
    Xa = (Xb - T_b_a[:3, 3]) @ T_b_a[:3, :3]  # inverse of Xb = R Xa + t
    return Xa, project(Xb, K)


def _err(T_est, T_true):
    E = np.linalg.inv(T_true) @ T_est
    return E, np.linalg.norm(E[:3, 3]), np.degrees(np.linalg.norm(cv2.Rodrigues(E[:3, :3])[0]))


T_AB = np.eye(4)
T_AB[:3, :3] = cv2.Rodrigues(np.array([[0.02], [0.2], [-0.03]]))[0]
T_AB[:3, 3] = [0.6, -0.1, 1.2]


def test_recovers_the_pose_despite_outliers():
    rng = np.random.default_rng(0)
    Xa, xb = _scene(rng, 120, T_AB)
    xb = xb + rng.normal(scale=0.3, size=xb.shape)
    bad = rng.choice(120, 40, replace=False)
    xb[bad] = rng.uniform([0, 0], [160, 120], size=(40, 2))
    est = solve_pnp(Xa, xb, K, threshold_px=1.5)
    _, te, re = _err(est.T_a_b, T_AB)
    assert te < 0.05 and re < 0.3
    assert est.n_inliers >= 75 and est.inliers[bad].sum() <= 3 and est.rmse_px < 0.6
    assert est.translation_known


def test_covariance_matches_the_spread_of_estimates_under_pixel_noise():
    rng = np.random.default_rng(1)
    Xa, xb0 = _scene(rng, 60, T_AB)
    nees = []
    for _ in range(120):
        est = solve_pnp(Xa, xb0 + rng.normal(scale=0.5, size=xb0.shape), K, threshold_px=3.0, min_sigma_px=0.01)
        E, _, _ = _err(est.T_a_b, T_AB)
        d = np.r_[E[:3, 3], cv2.Rodrigues(E[:3, :3])[0].ravel()]
        nees.append(d @ np.linalg.solve(est.covariance, d))
        assert np.allclose(est.covariance, est.covariance.T) and np.linalg.eigvalsh(est.covariance).min() > 0
    # chi-square with 6 degrees of freedom: mean 6
    assert 4.5 < np.mean(nees) < 8.0


def test_fewer_inliers_give_a_larger_covariance():
    rng = np.random.default_rng(2)
    Xa, xb = _scene(rng, 200, T_AB)
    xb = xb + rng.normal(scale=0.5, size=xb.shape)
    many = solve_pnp(Xa, xb, K)
    few = solve_pnp(Xa[:25], xb[:25], K)
    assert few.n_inliers < many.n_inliers
    assert np.trace(few.covariance[:3, :3]) > 2 * np.trace(many.covariance[:3, :3])
    assert np.trace(few.covariance[3:, 3:]) > 2 * np.trace(many.covariance[3:, 3:])


def test_too_few_points_give_none():
    rng = np.random.default_rng(3)
    Xa, xb = _scene(rng, 5, T_AB)
    assert solve_pnp(Xa, xb, K) is None
    assert solve_pnp(np.zeros((20, 3)), np.zeros((20, 2)), K) is None  # all points degenerate


@pytest.fixture(scope="module")
def revisit():
    env = world.SynthEnvironment(0, "meadow_summer", 500)
    P = env.camera_poses  # the camera's own (body-axes) frame: B is its optical rotation
    yaw = np.degrees(env.camera_yaw)
    d = np.linalg.norm(P[:, None, :2] - P[None, :, :2], axis=2)
    dy = np.abs(wrap_angle_deg(yaw[:, None] - yaw[None]))
    i, j = np.nonzero((d < 1.0) & (dy < 10) & (np.arange(500)[None] - np.arange(500)[:, None] > 100))
    pairs = list(zip(i[::12][:4], j[::12][:4]))
    ext = FeatureExtractor()
    out = []
    for m, q in pairs:
        fm = ext.extract(*env.render(int(m)))
        fq = ext.extract(*env.render(int(q)))
        out.append((fm, fq, P[m], P[q]))
    return out, env.K


def test_real_revisits_give_the_ground_truth_camera_pose(revisit):
    pairs, K_env = revisit
    good = 0
    for fm, fq, pose_m, pose_q in pairs:
        iq, im = match_features(fq, fm)
        ok = fm.valid_depth[im] & (fm.depth[im] < 100)
        est = solve_pnp(backproject(fm.keypoints[im[ok]], fm.depth[im[ok]], K_env), fq.keypoints[iq[ok]], K_env)
        if est is None or est.n_inliers < 25:
            continue
        good += 1
        T_cam = np.linalg.inv(B) @ pose_to_matrix(relative_pose(pose_m, pose_q)) @ B
        _, te, re = _err(est.T_a_b, T_cam)
        assert te < 0.5 and re < 5, (te, re, est.n_inliers)
    assert good >= 3
