"""``[x y z qx qy qz qw]`` pose arrays <-> ``gtsam.Pose3``, the one conversion every part of the graph uses."""

from __future__ import annotations

import gtsam
import numpy as np

__all__ = ["from_pose3", "to_pose3"]


def to_pose3(p: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Quaternion(p[6], p[3], p[4], p[5]), gtsam.Point3(*p[:3]))


def from_pose3(T: gtsam.Pose3) -> np.ndarray:
    q = T.rotation().toQuaternion().coeffs()  # (x, y, z, w)
    out = np.concatenate([np.asarray(T.translation(), dtype=np.float64), q])
    if out[6] < 0:
        out[3:] = -out[3:]
    return out
