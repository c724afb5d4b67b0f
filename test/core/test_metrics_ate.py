"""ATE (RMSE after SE(3) alignment): closed-form checks and agreement with evo."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.geometry import matrix_to_quat
from airloop_core.metrics.ate import associate, ate, umeyama_alignment


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _trajectory(n=200, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 4 * np.pi, n)
    return np.stack([20 * np.cos(t), 10 * np.sin(2 * t), 0.5 * np.sin(t)], 1) + 0.1 * rng.standard_normal((n, 3))


def test_rigidly_moved_trajectory_has_zero_ate_and_alignment_recovers_the_motion():
    gt = _trajectory()
    R, t = _rot([0.3, -0.2, 1.0], 1.1), np.array([5.0, -3.0, 2.0])
    est = (gt - t) @ R  # est = R^T (gt - t), so gt = R est + t
    res = ate(est, gt)
    assert res.rmse < 1e-9
    np.testing.assert_allclose(res.rotation, R, atol=1e-9)
    np.testing.assert_allclose(res.translation, t, atol=1e-9)
    assert ate(est, gt, align=False).rmse > 1.0


def test_known_perturbation_gives_its_rmse():
    gt = _trajectory()
    # Zero-mean perturbation orthogonal to every rigid motion: alternating +-d along z
    # on points symmetric in x/y would still be fit partly by a rotation, so use a
    # perturbation with zero mean and zero cross-covariance with the centred points.
    rng = np.random.default_rng(3)
    d = rng.standard_normal((len(gt), 3))
    xc = gt - gt.mean(0)
    d -= d.mean(0)
    d -= xc @ np.linalg.lstsq(xc, d, rcond=None)[0]  # remove what a linear map of the points explains
    d *= 0.25 / np.sqrt(np.mean((d ** 2).sum(1)))
    res = ate(gt + d, gt)
    assert res.rmse == pytest.approx(0.25, rel=1e-6)
    np.testing.assert_allclose(res.rotation, np.eye(3), atol=1e-9)


def test_no_scale_is_estimated():
    gt = _trajectory()
    res = ate(2.0 * gt, gt)
    assert res.rmse > 5.0
    _, _, s = umeyama_alignment(2.0 * gt, gt, with_scale=True)
    assert s == pytest.approx(0.5, rel=1e-9)


def test_bad_input_is_named():
    gt = _trajectory(10)
    with pytest.raises(ValueError, match="differ in length"):
        ate(gt[:5], gt)
    bad = gt.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="estimate contains NaN"):
        ate(bad, gt)
    with pytest.raises(ValueError, match="shape"):
        ate(gt[:, :2], gt[:, :2])
    line = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], 1)
    with pytest.raises(ValueError, match="collinear"):
        ate(line, line)


def test_associate_matches_nearest_stamps_once():
    a = np.array([0.0, 1.0, 2.0, 3.0])
    b = np.array([2.004, 0.001, 5.0, 1.02, 0.999])
    ia, ib = associate(a, b, max_diff=0.01)
    assert ia.tolist() == [0, 1, 2]
    assert ib.tolist() == [1, 4, 0]


def test_agrees_with_evo():
    pytest.importorskip("evo.core")  # a dev dependency in requirements.txt
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    gt = _trajectory(300, seed=1)
    rng = np.random.default_rng(7)
    drift = np.cumsum(0.05 * rng.standard_normal((len(gt), 3)), 0)
    R = _rot([0.1, 0.2, 1.0], 0.4)
    est = (gt + drift) @ R.T + np.array([1.0, 2.0, 0.5])
    stamps = np.arange(len(gt), dtype=float) * 0.1
    q = np.tile(matrix_to_quat(np.eye(3)), (len(gt), 1))  # xyzw
    wxyz = q[:, [3, 0, 1, 2]]
    traj_est = PoseTrajectory3D(positions_xyz=est, orientations_quat_wxyz=wxyz, timestamps=stamps)
    traj_ref = PoseTrajectory3D(positions_xyz=gt, orientations_quat_wxyz=wxyz, timestamps=stamps)
    traj_est.align(traj_ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    ours = ate(est, gt)
    assert ours.rmse == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)
    assert ours.rmse > 0.1
