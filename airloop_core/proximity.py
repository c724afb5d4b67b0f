"""Proximity loop proposals: once a session is tied into an older map, look where the robot is.

Appearance retrieval fails across conditions (yesterday's summer, today's snow): the descriptor
of a revisit is not near the old one. Once the pose graph has tied today's odometry segment
into the older map (one consistent frame), today's pose in that map says where yesterday's
keyframes of the same place are, whatever their descriptors (RTAB-Map's proximity detection).
The keyframes within the pose's uncertainty become verification jobs; the geometric verifier
decides, as for any appearance match.

The search disc around the predicted map position of the new keyframe has radius

    r = min(r_max, r_base + n_sigma * sigma_xy + drift * d)

where ``sigma_xy`` is the standard deviation along the worst horizontal direction of the
newest optimised keyframe's marginal covariance (its largest xy-block eigenvalue, square
root), ``d`` the odometry distance from that keyframe to the new one and ``drift`` the
odometry's relative drift over that stretch; ``r_base`` covers the distance at which two
views still overlap. An unknown covariance (all zero) counts as ``sigma_xy = 0``; a bad one
(NaN, not symmetric positive semi-definite) raises :class:`BadUncertainty`, and the caller
falls back to ``r_max``. Among the keyframes in the disc those whose heading differs by more
than ``max_yaw_deg`` (+ n_sigma sigma_yaw) look elsewhere and are left out; the nearest
``max_per_keyframe`` remain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .checks import require_non_negative
from .geometry import wrap_angle_deg
from .rejection import ReasonError

__all__ = ["BadUncertainty", "ProximityConfig", "horizontal_sigma", "search_radius", "select_nearby", "REASONS"]

REASONS = {
    "covariance_malformed": "the pose covariance is not 36 values",
    "covariance_non_finite": "the pose covariance holds NaN or inf",
    "covariance_not_spd": "the pose covariance is not symmetric positive semi-definite",
}


class BadUncertainty(ReasonError):
    """A pose covariance that cannot be used; ``reason`` is a key of :data:`REASONS`."""

    REASONS = REASONS


@dataclass(frozen=True)
class ProximityConfig:
    """The search's parameters (module docstring); the node's ``proximity.*``."""

    base_radius_m: float = 3.0
    n_sigma: float = 3.0
    max_radius_m: float = 10.0
    drift_per_m: float = 0.05
    max_yaw_deg: float = 30.0
    max_per_keyframe: int = 2

    def __post_init__(self):
        require_non_negative({name: getattr(self, name)
                              for name in ("base_radius_m", "n_sigma", "max_radius_m", "drift_per_m", "max_yaw_deg")})
        if self.max_radius_m < self.base_radius_m:
            raise ValueError(f"max_radius_m {self.max_radius_m} < base_radius_m {self.base_radius_m}")
        k = self.max_per_keyframe
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not math.isfinite(k) or int(k) != k or k < 0:
            raise ValueError(f"max_per_keyframe must be an integer >= 0, got {k!r}")
        object.__setattr__(self, "max_per_keyframe", int(k))  # a whole float is the integer it stands for


def _checked(cov) -> np.ndarray | None:
    """The 6x6 covariance, or None when all zero (unknown); BadUncertainty when unusable."""
    c = np.asarray(cov, np.float64)
    if c.size != 36:
        raise BadUncertainty("covariance_malformed", f"{c.size} values")
    c = c.reshape(6, 6)
    if not np.isfinite(c).all():
        raise BadUncertainty("covariance_non_finite", "NaN or inf in the covariance")
    if not c.any():
        return None
    scale = max(float(np.abs(c).max()), 1e-300)
    if np.abs(c - c.T).max() > 1e-6 * scale:
        raise BadUncertainty("covariance_not_spd", "not symmetric")
    if np.linalg.eigvalsh(c).min() < -1e-9 * scale:
        raise BadUncertainty("covariance_not_spd", "a negative eigenvalue")
    return c


def horizontal_sigma(cov) -> tuple[float, float]:
    """(sigma_xy m, sigma_yaw deg) of a 6x6 covariance (x y z rot_x rot_y rot_z); (0, 0) when unknown."""
    c = _checked(cov)
    if c is None:
        return 0.0, 0.0
    sxy = math.sqrt(max(float(np.linalg.eigvalsh(c[:2, :2]).max()), 0.0))
    return sxy, math.degrees(math.sqrt(max(c[5, 5], 0.0)))


def search_radius(cfg: ProximityConfig, sigma_xy: float, travelled_m: float) -> float:
    """The disc's radius (module docstring): never above ``cfg.max_radius_m``."""
    r = cfg.base_radius_m + cfg.n_sigma * sigma_xy + cfg.drift_per_m * max(travelled_m, 0.0)
    return float(min(cfg.max_radius_m, r)) if math.isfinite(r) else cfg.max_radius_m


def select_nearby(ids: np.ndarray, distances: np.ndarray, yaws_deg: np.ndarray, query_yaw_deg: float,
                  cfg: ProximityConfig, sigma_yaw_deg: float = 0.0) -> np.ndarray:
    """Of ``ids`` (nearest first, as :meth:`SpatialGrid.within` gives them), those looking the same way.

    A keyframe whose heading differs from the query's by more than ``max_yaw_deg + n_sigma *
    sigma_yaw_deg`` sees another view; the first ``max_per_keyframe`` of the rest are returned.
    """
    ids = np.asarray(ids, np.int64)
    if ids.size == 0 or cfg.max_per_keyframe == 0:
        return ids[:0]
    dyaw = np.abs(wrap_angle_deg(np.asarray(yaws_deg, np.float64) - query_yaw_deg))
    keep = dyaw <= cfg.max_yaw_deg + cfg.n_sigma * sigma_yaw_deg
    del distances  # the order is already nearest first
    return ids[keep][:cfg.max_per_keyframe]
