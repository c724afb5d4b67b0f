"""Relative pose without depth: essential matrix (USAC MAGSAC++) + recoverPose.

Gives the rotation and the DIRECTION of translation only (unit vector): the
metric scale is not observable from two views. Pixels are ideal pinhole ones (with
lens distortion the caller undistorts them first: ``distortion.undistort_pixels``). The rotation covariance is the
Gauss-Newton one of the Sampson error over the inliers, with rotation and the
two degrees of freedom of the translation direction as parameters.

With little parallax (a revisit from nearly the same spot, or far scenery)
the essential matrix is degenerate and its rotation unreliable, while a pure
rotation explains the inliers: then the rotation is fitted alone (bearing
vectors, least squares) and the translation is reported as zero (unknown).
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


def _bearings(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    b = np.c_[x, np.ones(len(x))] @ np.linalg.inv(K).T
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def _rotation_only(x_m, x_q, K):
    """R_mq (least squares over bearings) and the pixel errors of the pure-rotation model."""
    bm, bq = _bearings(x_m, K), _bearings(x_q, K)
    U, _, Vt = np.linalg.svd(bm.T @ bq)  # R_mq maps query bearings onto match bearings
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R_mq = U @ D @ Vt
    return R_mq, _rotation_residuals(R_mq, x_m, x_q, K)


def _rotation_residuals(R_mq, x_m, x_q, K):
    Xq = _bearings(x_m, K) @ R_mq  # rows: R_mq^T b_m, the match bearings in the query camera
    uv = Xq[:, :2] / np.maximum(Xq[:, 2:], 1e-9) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return (uv - x_q).ravel()


def _homography_inliers(x_m, x_q, threshold_px, confidence, max_iters):
    try:
        H, mask = cv2.findHomography(x_m, x_q, cv2.USAC_MAGSAC, float(threshold_px), maxIters=int(max_iters),
                                     confidence=float(confidence))
    except cv2.error:
        return None
    if H is None or mask is None or mask.sum() < 8:
        return None
    return mask.ravel().astype(bool)


def solve_essential(x_m: np.ndarray, x_q: np.ndarray, K: np.ndarray, threshold_px: float = 1.0,
                    confidence: float = 0.999, max_iters: int = 1000, min_sigma_px: float = 0.3,
                    translation_variance: float = 1e4, rotation_only_px: float = 1.5):
    """PoseEstimate of camera q in camera m's frame (unit translation, or zero: unknown), or None.

    Its 6x6 covariance has the fitted rotation block and ``translation_variance``
    (m^2) on each translation axis. When a pure rotation explains the inliers
    within ``rotation_only_px`` (median), the rotation-only fit is returned
    with a zero translation.
    """
    x_m = np.ascontiguousarray(x_m, np.float64)
    x_q = np.ascontiguousarray(x_q, np.float64)
    if len(x_m) < 8:
        return None
    E_inl = None
    try:
        E, mask = cv2.findEssentialMat(x_m, x_q, K, method=cv2.USAC_MAGSAC, prob=float(confidence),
                                       threshold=float(threshold_px), maxIters=int(max_iters))
        if E is not None and E.shape == (3, 3) and mask is not None and mask.sum() >= 8:
            _, R, t, pmask = cv2.recoverPose(E, x_m, x_q, K, mask=mask.astype(np.uint8).copy())
            E_inl = pmask.ravel() > 0
            if E_inl.sum() < 8:
                E_inl = None
    except cv2.error:
        E_inl = None
    # the pure-rotation model, on the essential inliers or (no essential model: no parallax to
    # fit one) on the inliers of a robust homography, which a pure rotation also is
    rot_inl = E_inl if E_inl is not None else _homography_inliers(x_m, x_q, threshold_px, confidence, max_iters)
    if rot_inl is not None:
        R_rot, r_rot = _rotation_only(x_m[rot_inl], x_q[rot_inl], K)
        if np.median(np.hypot(r_rot[0::2], r_rot[1::2])) <= rotation_only_px:
            rot_cov, _, _, cond = gauss_newton_covariance(
                lambda p: _rotation_residuals(R_rot @ cv2.Rodrigues(p.reshape(3, 1))[0], x_m[rot_inl], x_q[rot_inl],
                                              K), 3, min_sigma_px)
            if rot_cov is None:
                return None
            T = np.eye(4)
            T[:3, :3] = R_rot
            return PoseEstimate(T_a_b=T, covariance=monocular_covariance(rot_cov, translation_variance),
                                inliers=rot_inl, rmse_px=float(np.sqrt(np.mean(r_rot ** 2) * 2)), cond=cond,
                                translation_known=False)
    if E_inl is None:
        return None
    inl = E_inl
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
