"""The pose ground-truth rule: two frames show the same place when their poses are close.

    same_place(a, b)  iff  ||p_a - p_b|| < max_dist_m  and  |wrap(yaw_a - yaw_b)| < max_yaw_deg

Both comparisons are strict, as the paper defines loop closures ("distance
less than 10m and yaw difference less than 15 deg", Sec. V-B). Yaw is the
rotation about the world z axis (:func:`airloop_core.geometry.yaw_from_quat`)
and the difference is wrapped into [-180, 180) (:func:`wrap_angle_deg`).

This is the one home of the rule. Its users:

* the training labeler (:class:`airloop_core.memory.PoseLabeler`): positive =
  ``same_place`` at the positive thresholds, negative = not ``same_place`` at
  the negative thresholds (so ``d >= neg_dist`` or ``|dyaw| >= neg_yaw``);
* the benchmark's all-vs-all test ground truth (``airloop_bench.groundtruth``);
* the demo's scoring of the node's candidates (``airloop_ros.replay.demo``).
"""

from __future__ import annotations

import numpy as np

from .checks import require_non_negative
from .geometry import wrap_angle_deg, yaw_from_quat

__all__ = ["pose_differences", "within", "same_place"]


def _poses(x, name: str) -> np.ndarray:
    p = np.asarray(x, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] != 7:
        raise ValueError(f"{name} must have shape (..., 7) as [x,y,z,qx,qy,qz,qw], got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN/inf (a frame without a pose has no ground truth)")
    return p


def pose_differences(a, b, *, planar: bool = False, wrap_yaw: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(distance, |yaw difference| in degrees)`` of poses ``a`` and ``b`` (shapes ``(..., 7)``, broadcast).

    ``planar``: distance in the x-y plane only (GPS/INS northing-easting).
    ``wrap_yaw=False`` leaves the difference unwrapped (179 vs -179 deg gives
    358 deg), which reproduces a bug of the reference labeler.
    """
    pa, pb = _poses(a, "poses a"), _poses(b, "poses b")
    dims = 2 if planar else 3
    dist = np.sqrt(((pa[..., :dims] - pb[..., :dims]) ** 2).sum(axis=-1))
    dyaw = np.degrees(np.asarray(yaw_from_quat(pa[..., 3:]))) - np.degrees(np.asarray(yaw_from_quat(pb[..., 3:])))
    if wrap_yaw:
        dyaw = wrap_angle_deg(dyaw)
    return dist, np.abs(dyaw)


def within(dist, dyaw_deg, max_dist_m: float, max_yaw_deg: float) -> np.ndarray:
    """The rule on precomputed :func:`pose_differences`: ``dist < max_dist_m and dyaw_deg < max_yaw_deg``."""
    require_non_negative(dict(max_dist_m=max_dist_m, max_yaw_deg=max_yaw_deg))
    return (np.asarray(dist) < max_dist_m) & (np.asarray(dyaw_deg) < max_yaw_deg)


def same_place(a, b, max_dist_m: float, max_yaw_deg: float, *, planar: bool = False,
               wrap_yaw: bool = True) -> np.ndarray:
    """Boolean (broadcast shape of ``a`` and ``b`` without the 7): strictly within both thresholds."""
    dist, dyaw = pose_differences(a, b, planar=planar, wrap_yaw=wrap_yaw)
    return within(dist, dyaw, max_dist_m, max_yaw_deg)
