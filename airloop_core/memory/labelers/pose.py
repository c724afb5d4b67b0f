"""Distance + heading labels (RobotCar-style ground truth)."""

from __future__ import annotations

import numpy as np

from ...checks import require_non_negative
from ...groundtruth import pose_differences, within
from ..frame_meta import FrameMeta, StoredMeta
from ..relations import NEGATIVE, POSITIVE, UNKNOWN
from .base import Labeler

__all__ = ["PoseLabeler"]


class PoseLabeler(Labeler):
    """Label a pair by position distance d and heading difference dyaw.

    The rule is :func:`airloop_core.groundtruth.same_place` (strict ``<`` on both):

    positive  iff  d <  pos_dist_m  and |dyaw| <  pos_yaw_deg
    negative  iff  d >= neg_dist_m  or  |dyaw| >= neg_yaw_deg
    unknown   otherwise, and whenever either frame has no pose.

    With ``pos <= neg`` thresholds the two sets are disjoint. Defaults are the
    RobotCar training labels of the reference code: positive within 20 m and
    15 deg, negative beyond 40 m or 15 deg. The reference writes ``<= 20 m``
    for a training positive; here a pair at exactly 20 m is unknown (one rule
    for training and test ground truth; only that exact distance differs).
    (RobotCar *test* labels: positive < 10 m and < 15 deg.)

    ``dyaw = wrap(yaw_b - yaw_a)`` into [-180, 180) when ``wrap_yaw`` (default);
    ``wrap_yaw=False`` reproduces the reference bug (179 vs -179 deg -> 358 deg).
    ``planar=True`` measures d in the x-y plane only (GPS/INS northing-easting).
    """

    def __init__(
        self,
        pos_dist_m: float = 20.0,
        pos_yaw_deg: float = 15.0,
        neg_dist_m: float = 40.0,
        neg_yaw_deg: float = 15.0,
        wrap_yaw: bool = True,
        planar: bool = False,
    ):
        require_non_negative(dict(pos_dist_m=pos_dist_m, pos_yaw_deg=pos_yaw_deg, neg_dist_m=neg_dist_m,
                                  neg_yaw_deg=neg_yaw_deg), "PoseLabeler ")
        if pos_dist_m > neg_dist_m:
            raise ValueError(f"PoseLabeler pos_dist_m={pos_dist_m} must be <= neg_dist_m={neg_dist_m}")
        if pos_yaw_deg > neg_yaw_deg:
            raise ValueError(f"PoseLabeler pos_yaw_deg={pos_yaw_deg} must be <= neg_yaw_deg={neg_yaw_deg}")
        self.pos_dist_m = float(pos_dist_m)
        self.pos_yaw_deg = float(pos_yaw_deg)
        self.neg_dist_m = float(neg_dist_m)
        self.neg_yaw_deg = float(neg_yaw_deg)
        self.wrap_yaw = bool(wrap_yaw)
        self.planar = bool(planar)

    def config(self) -> dict:
        return {
            "type": "PoseLabeler",
            "pos_dist_m": self.pos_dist_m,
            "pos_yaw_deg": self.pos_yaw_deg,
            "neg_dist_m": self.neg_dist_m,
            "neg_yaw_deg": self.neg_yaw_deg,
            "wrap_yaw": self.wrap_yaw,
            "planar": self.planar,
        }

    def label(self, new: FrameMeta, stored: StoredMeta) -> np.ndarray:
        n = len(stored)
        out = np.full(n, UNKNOWN, dtype=np.int8)
        if new.pose is None or n == 0:
            return out
        p = np.asarray(new.pose, dtype=np.float64)
        known = ~np.isnan(stored.pose).any(axis=1)
        if not known.any():
            return out
        sp = stored.pose[known]
        dist, dyaw = pose_differences(sp, p, planar=self.planar, wrap_yaw=self.wrap_yaw)
        lab = np.full(sp.shape[0], UNKNOWN, dtype=np.int8)
        lab[within(dist, dyaw, self.pos_dist_m, self.pos_yaw_deg)] = POSITIVE
        lab[~within(dist, dyaw, self.neg_dist_m, self.neg_yaw_deg)] = NEGATIVE
        out[known] = lab
        return out
