"""Metric relative pose from 3-D points of one keyframe seen in another's image (PnP).

The 3-D points live in camera frame A (back-projected from A's depth with K);
their 2-D observations are pixels of camera B. Pixels are ideal pinhole ones: with
lens distortion the caller undistorts them first (``distortion.undistort_pixels``). OpenCV's USAC (MAGSAC++)
rejects outliers, Levenberg-Marquardt refines on the inliers, and the
covariance is the Gauss-Newton one of the reprojection error at the solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .covariance import gauss_newton_covariance, perturb_right

__all__ = ["PoseEstimate", "backproject", "project", "solve_pnp"]


@dataclass
class PoseEstimate:
    """T_a_b (4x4, pose of camera b in camera a's frame) with its covariance.

    covariance: 6x6 (x y z rot_x rot_y rot_z) of a right perturbation of T_a_b.
    inliers: bool mask over the correspondences given. rmse_px: reprojection RMS
    over the inliers. cond: condition number of the Gauss-Newton Hessian.
    translation_known: False when only the direction of translation is (monocular).
    """

    T_a_b: np.ndarray
    covariance: np.ndarray
    inliers: np.ndarray
    rmse_px: float
    cond: float
    translation_known: bool = True

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def backproject(pts: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points of pixels (N, 2) at depths (N,) along the optical axis."""
    u, v = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64)
    z = depth.astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)


def project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of camera-frame points (N, 3) (z must be > 0)."""
    return np.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], 1)


def _to_T(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).ravel()
    return T


def _errors(T_b_a: np.ndarray, X_a: np.ndarray, x_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    Xb = X_a @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    err = np.full(len(X_a), np.inf)
    front = Xb[:, 2] > 1e-6
    err[front] = np.linalg.norm(project(Xb[front], K) - x_b[front], axis=1)
    return err


def solve_pnp(X_a: np.ndarray, x_b: np.ndarray, K: np.ndarray, threshold_px: float = 2.0,
              confidence: float = 0.999, max_iters: int = 1000, min_sigma_px: float = 0.3,
              refine_iters: int = 2) -> PoseEstimate | None:
    """Pose of camera b in camera a's frame from 3-D points X_a (N, 3) seen at pixels x_b (N, 2).

    None when USAC finds no model (fewer than 6 points, or all degenerate).
    """
    X_a = np.ascontiguousarray(X_a, np.float64)
    x_b = np.ascontiguousarray(x_b, np.float64)
    if len(X_a) < 6:
        return None
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(X_a, x_b, K, None, iterationsCount=int(max_iters),
                                                 reprojectionError=float(threshold_px),
                                                 confidence=float(confidence), flags=cv2.USAC_MAGSAC)
    except cv2.error:
        return None
    if not ok or idx is None or len(idx) < 6:
        return None
    inl = np.zeros(len(X_a), bool)
    inl[np.asarray(idx).ravel()] = True
    for _ in range(max(1, int(refine_iters))):
        if inl.sum() < 6:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(X_a[inl], x_b[inl], K, None, rvec, tvec)
        # inliers re-selected under the refined pose (the USAC set is of its minimal model)
        inl = _errors(_to_T(rvec, tvec), X_a, x_b, K) < threshold_px
    if inl.sum() < 6:
        return None
    T_b_a = _to_T(rvec, tvec)
    T_a_b = np.linalg.inv(T_b_a)
    Xi, xi = X_a[inl], x_b[inl]

    def residuals(delta):
        Tba = np.linalg.inv(perturb_right(T_a_b, delta))
        Xb = Xi @ Tba[:3, :3].T + Tba[:3, 3]
        return (project(Xb, K) - xi).ravel()

    r = residuals(np.zeros(6))
    cov, _, _, cond = gauss_newton_covariance(residuals, 6, min_sigma_px)
    if cov is None:
        return None
    return PoseEstimate(T_a_b=T_a_b, covariance=cov, inliers=inl, rmse_px=float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2)),
                        cond=cond)
