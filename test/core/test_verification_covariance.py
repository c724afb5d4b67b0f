"""Gauss-Newton covariance: known linear problems, adjoint identity, SPD guarantees."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from airloop_core.verification.covariance import (
    adjoint,
    ensure_spd,
    gauss_newton_covariance,
    monocular_covariance,
    perturb_right,
    transform_covariance,
)


def _random_T(rng):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rng.normal(size=(3, 1)))[0]
    T[:3, 3] = rng.normal(size=3) * 3
    return T


def test_linear_least_squares_gives_sigma2_times_inverse_normal_matrix():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(200, 4))
    r0 = rng.normal(size=200) * 0.7
    cov, sigma2, H, cond = gauss_newton_covariance(lambda d: r0 + A @ d, 4, min_sigma=1e-3)
    np.testing.assert_allclose(sigma2, r0 @ r0 / 196)
    np.testing.assert_allclose(H, A.T @ A, rtol=1e-6)
    np.testing.assert_allclose(cov, sigma2 * np.linalg.inv(A.T @ A), rtol=1e-6)
    assert np.isfinite(cond) and cond >= 1


def test_fewer_residuals_give_a_larger_covariance_and_perfect_fits_keep_the_floor():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(400, 6))
    r0 = rng.normal(size=400)
    big, *_ = gauss_newton_covariance(lambda d: r0 + A @ d, 6, 1e-3)
    small, *_ = gauss_newton_covariance(lambda d: r0[:40] + A[:40] @ d, 6, 1e-3)
    assert np.all(np.diag(small) > np.diag(big))
    exact, sigma2, *_ = gauss_newton_covariance(lambda d: A @ d, 6, min_sigma=0.5)
    assert sigma2 == 0.25 and np.linalg.eigvalsh(exact).min() > 0


def test_unobservable_parameter_is_reported_by_the_condition_number():
    A = np.random.default_rng(2).normal(size=(50, 3))
    A[:, 2] = 0.0
    cov, _, _, cond = gauss_newton_covariance(lambda d: A @ d + 0.1, 3, 0.1)
    assert cond > 1e12 or cov is None
    with pytest.raises(ValueError, match="residuals"):
        gauss_newton_covariance(lambda d: d[:2], 3, 0.1)


def test_adjoint_moves_a_right_perturbation_through_a_transform():
    rng = np.random.default_rng(4)
    T, S = _random_T(rng), _random_T(rng)
    d = rng.normal(size=6) * 1e-6  # second-order terms ~1e-11
    # S Exp(d) S^-1 == Exp(Ad_S d)
    np.testing.assert_allclose(S @ perturb_right(np.eye(4), d) @ np.linalg.inv(S),
                               perturb_right(np.eye(4), adjoint(S) @ d), atol=1e-10)
    # (T Exp(d))^-1 == T^-1 Exp(-Ad_T d): how an inverted estimate's covariance is moved
    np.testing.assert_allclose(np.linalg.inv(perturb_right(T, d)),
                               perturb_right(np.linalg.inv(T), -adjoint(T) @ d), atol=1e-10)
    c = transform_covariance(np.eye(6), S)
    np.testing.assert_allclose(c, adjoint(S) @ adjoint(S).T, atol=1e-9)


def test_spd_and_monocular_shape():
    c = ensure_spd(np.array([[1.0, 2.0], [0.0, -3.0]]))
    assert np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() > 0
    m = monocular_covariance(np.diag([1e-4, 2e-4, 3e-4]), 1e4)
    np.testing.assert_allclose(np.diag(m), [1e4, 1e4, 1e4, 1e-4, 2e-4, 3e-4])
    with pytest.raises(ValueError, match="translation_variance"):
        monocular_covariance(np.eye(3), 0.0)
