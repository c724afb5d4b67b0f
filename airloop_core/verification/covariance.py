"""Covariance of an estimated relative pose from its residuals (Gauss-Newton).

Convention (used by every estimator here and by the ROS message): the 6x6
covariance, order (x y z rot_x rot_y rot_z), is that of a RIGHT perturbation
of the estimate, ``T_true = T_est * Exp(delta)``, ``delta = (rho, phi)``: the
error expressed in the child (query) frame, as pose-graph libraries model the
noise of a between-edge.

``Cov = s^2 (J^T J)^-1`` with J the Jacobian of the residuals with respect to
``delta`` (central differences) and ``s^2 = sum r^2 / (m - p)`` the residual
variance (m residuals, p parameters), floored so a perfect fit still reports
the measurement noise of a pixel rather than zero.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["perturb_right", "adjoint", "gauss_newton_covariance", "transform_covariance",
           "monocular_covariance", "ensure_spd"]

# Smallest variance any axis may report: keeps the matrix positive definite.
_MIN_VARIANCE = 1e-12


def perturb_right(T: np.ndarray, delta) -> np.ndarray:
    """``T * Exp(delta)``, delta = (rho (3), phi (3)); first-order exact at delta = 0."""
    d = np.asarray(delta, np.float64)
    E = np.eye(4)
    E[:3, :3] = cv2.Rodrigues(d[3:6].reshape(3, 1))[0]
    E[:3, 3] = d[:3]
    return T @ E


def _skew(v) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of a rigid transform for (rho, phi) order: ``T Exp(d) T^-1 = Exp(Ad d)``."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = _skew(t) @ R
    A[3:, 3:] = R
    return A


def ensure_spd(cov: np.ndarray, min_variance: float = _MIN_VARIANCE) -> np.ndarray:
    """Symmetric positive-definite copy: eigenvalues clamped to ``min_variance``."""
    c = 0.5 * (np.asarray(cov, np.float64) + np.asarray(cov, np.float64).T)
    w, V = np.linalg.eigh(c)
    w = np.maximum(w, min_variance)
    out = (V * w) @ V.T
    return 0.5 * (out + out.T)


def transform_covariance(cov: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Covariance of ``Ad_T delta``: ``Ad cov Ad^T`` (re-expresses the perturbation through T)."""
    A = adjoint(T)
    return ensure_spd(A @ cov @ A.T)


def gauss_newton_covariance(residual_fn, n_params: int, min_sigma: float, eps: float = 1e-6):
    """(cov, sigma2, H, cond) of a least-squares solution at parameters 0.

    residual_fn(delta (n_params,)) -> residual vector (m,), m > n_params.
    sigma2 = max(sum r^2 / (m - p), min_sigma^2). cond = condition number of H
    (inf when singular): callers reject degenerate geometry with it.
    """
    r0 = np.asarray(residual_fn(np.zeros(n_params)), np.float64)
    m = r0.size
    if m <= n_params:
        raise ValueError(f"need more residuals ({m}) than parameters ({n_params})")
    J = np.empty((m, n_params))
    for k in range(n_params):
        d = np.zeros(n_params)
        d[k] = eps
        J[:, k] = (np.asarray(residual_fn(d)) - np.asarray(residual_fn(-d))) / (2 * eps)
    H = J.T @ J
    sigma2 = max(float(r0 @ r0) / (m - n_params), float(min_sigma) ** 2)
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    if not np.all(np.isfinite(w)) or w[-1] <= 0:
        return None, sigma2, H, np.inf
    cond = float(w[-1] / max(w[0], 1e-300)) if w[0] > 0 else np.inf
    w = np.maximum(w, w[-1] * 1e-15)
    cov = sigma2 * (V / w) @ V.T
    return ensure_spd(cov), sigma2, H, cond


def monocular_covariance(rot_cov: np.ndarray, translation_variance: float) -> np.ndarray:
    """6x6 of a translation-direction-only solution: the rotation block from the
    fit, a large isotropic translation variance (metric scale is unknown)."""
    if not (np.isfinite(translation_variance) and translation_variance > 0):
        raise ValueError(f"translation_variance must be > 0, got {translation_variance!r}")
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * float(translation_variance)
    cov[3:, 3:] = np.asarray(rot_cov, np.float64)
    return ensure_spd(cov)
