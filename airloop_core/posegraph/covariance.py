"""6x6 pose covariances: validation and the two tangent orders in use.

ROS messages (``nav_msgs/Odometry``, ``airloop_msgs/LoopCandidate``) order a
pose covariance (x, y, z, rot_x, rot_y, rot_z): translation first. GTSAM's
``Pose3`` tangent vector is (rot_x, rot_y, rot_z, x, y, z): rotation first.
Converting is a symmetric permutation of the blocks, nothing else.
"""

from __future__ import annotations

import numpy as np

from airloop_core.rejection import ReasonError

__all__ = ["COVARIANCE_REASONS", "InvalidCovariance", "check_covariance", "gtsam_to_ros", "ros_to_gtsam"]

COVARIANCE_REASONS = {
    "covariance_shape": "not 36 values / a 6x6 matrix",
    "covariance_non_finite": "contains NaN/inf",
    "covariance_not_symmetric": "differs from its transpose beyond rounding",
    "covariance_not_positive_definite": "zero, singular or with a negative eigenvalue",
}

# Index map: ros[i] = gtsam[_ROS_FROM_GTSAM[i]]  (x y z rx ry rz) <- (rx ry rz x y z)
_ROS_FROM_GTSAM = np.array([3, 4, 5, 0, 1, 2])
_GTSAM_FROM_ROS = np.array([3, 4, 5, 0, 1, 2])  # the swap is its own inverse


class InvalidCovariance(ReasonError):
    """A covariance refused by :func:`check_covariance`; ``reason`` is a key of COVARIANCE_REASONS."""

    REASONS = COVARIANCE_REASONS


def check_covariance(cov, name: str = "covariance", *, min_eigenvalue: float = 1e-12,
                     symmetry_tol: float = 1e-6) -> np.ndarray:
    """Validated symmetric float64 (6, 6) copy of ``cov`` (36 values row-major or 6x6).

    Raises :class:`InvalidCovariance` naming ``name`` when it is not finite, not
    symmetric (relative to its largest entry), or not positive definite (its
    smallest eigenvalue below ``min_eigenvalue``, e.g. an all-zero matrix).
    """
    c = np.asarray(cov, dtype=np.float64)
    if c.size != 36 or c.ndim not in (1, 2) or (c.ndim == 2 and c.shape != (6, 6)):
        raise InvalidCovariance("covariance_shape", f"{name} must be 36 values or 6x6, got shape {c.shape}")
    c = c.reshape(6, 6)
    if not np.all(np.isfinite(c)):
        raise InvalidCovariance("covariance_non_finite", f"{name} contains NaN/inf")
    scale = float(np.abs(c).max())
    if scale > 0 and float(np.abs(c - c.T).max()) > symmetry_tol * scale:
        raise InvalidCovariance("covariance_not_symmetric", f"{name} is not symmetric")
    c = 0.5 * (c + c.T)
    w = np.linalg.eigvalsh(c)
    if not w[0] > min_eigenvalue:
        raise InvalidCovariance("covariance_not_positive_definite",
                                f"{name} is not positive definite (smallest eigenvalue {w[0]:.3g})")
    return c


def ros_to_gtsam(cov) -> np.ndarray:
    """(x y z rx ry rz) 6x6 -> GTSAM Pose3 order (rx ry rz x y z)."""
    c = np.asarray(cov, dtype=np.float64).reshape(6, 6)
    return c[np.ix_(_GTSAM_FROM_ROS, _GTSAM_FROM_ROS)].copy()


def gtsam_to_ros(cov) -> np.ndarray:
    """GTSAM Pose3 order (rx ry rz x y z) 6x6 -> ROS order (x y z rx ry rz)."""
    c = np.asarray(cov, dtype=np.float64).reshape(6, 6)
    return c[np.ix_(_ROS_FROM_GTSAM, _ROS_FROM_GTSAM)].copy()
