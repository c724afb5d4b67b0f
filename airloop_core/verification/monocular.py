"""Relative pose without depth: essential matrix (USAC MAGSAC++) + recoverPose.

Gives the rotation and the DIRECTION of translation only (unit vector): the
metric scale is not observable from two views. The rotation covariance is the
Gauss-Newton one of the Sampson error over the inliers, with rotation and the
two degrees of freedom of the translation direction as parameters.
"""

from __future__ import annotations

import cv2
import numpy as np

from .covariance import gauss_newton_covariance, monocular_covariance
from .rgbd import PoseEstimate

__all__ = ["solve_essential", "sampson_errors"]


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def sampson_errors(R_mq: np.ndarray, t_mq: np.ndarray, x_m: np.ndarray, x_q: np.ndarray, K: np.ndarray):
    """Sampson distances (pixels) of correspondences under camera q's pose (R_mq, t_mq) in m's frame."""
    R_qm = R_mq.T
    t_qm = -R_mq.T @ t_mq
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ (_skew(t_qm) @ R_qm) @ Kinv
    h1 = np.c_[x_m, np.ones(len(x_m))]
    h2 = np.c_[x_q, np.ones(len(x_q))]
    Fx1 = h1 @ F.T
    Ftx2 = h2 @ F
    num = np.sum(h2 * Fx1, 1)
    den = np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
    return num / np.maximum(den, 1e-12)


def solve_essential(x_m: np.ndarray, x_q: np.ndarray, K: np.ndarray, threshold_px: float = 1.0,
                    confidence: float = 0.999, max_iters: int = 1000, min_sigma_px: float = 0.3,
                    translation_variance: float = 1e4):
    """PoseEstimate of camera q in camera m's frame (unit translation), or None.

    Its 6x6 covariance has the fitted rotation block and ``translation_variance``
    (m^2) on each translation axis.
    """
    x_m = np.ascontiguousarray(x_m, np.float64)
    x_q = np.ascontiguousarray(x_q, np.float64)
    if len(x_m) < 8:
        return None
    try:
        E, mask = cv2.findEssentialMat(x_m, x_q, K, method=cv2.USAC_MAGSAC, prob=float(confidence),
                                       threshold=float(threshold_px), maxIters=int(max_iters))
    except cv2.error:
        return None
    if E is None or E.shape != (3, 3) or mask is None:
        return None
    mask = mask.ravel().astype(bool)
    if mask.sum() < 8:
        return None
    try:
        n_good, R, t, pmask = cv2.recoverPose(E, x_m, x_q, K, mask=mask.astype(np.uint8).copy())
    except cv2.error:
        return None
    inl = pmask.ravel() > 0
    if inl.sum() < 8:
        return None
    # recoverPose: x_q = R x_m + t, i.e. T_q_m; invert for q's pose in m's frame.
    R_mq = R.T
    t_mq = -R.T @ t.ravel()
    t_mq = t_mq / max(np.linalg.norm(t_mq), 1e-12)
    # tangent basis of the translation direction (scale is not a parameter)
    a = np.eye(3)[int(np.argmin(np.abs(t_mq)))]
    e1 = np.cross(t_mq, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(t_mq, e1)
    xm, xq = x_m[inl], x_q[inl]

    def residuals(p):
        Rp = R_mq @ cv2.Rodrigues(p[:3].reshape(3, 1))[0]
        tp = t_mq + p[3] * e1 + p[4] * e2
        return sampson_errors(Rp, tp / np.linalg.norm(tp), xm, xq, K)

    r = residuals(np.zeros(5))
    cov5, _, _, cond = gauss_newton_covariance(residuals, 5, min_sigma_px)
    if cov5 is None:
        return None
    T = np.eye(4)
    T[:3, :3] = R_mq
    T[:3, 3] = t_mq
    cov = monocular_covariance(cov5[:3, :3], translation_variance)
    return PoseEstimate(T_a_b=T, covariance=cov, inliers=inl, rmse_px=float(np.sqrt(np.mean(r ** 2))),
                        cond=cond, translation_known=False)
