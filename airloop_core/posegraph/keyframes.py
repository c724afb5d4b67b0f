"""The odometry chain of :class:`.graph.PoseGraph`: keyframes in, one odometry edge between consecutive
keyframes of a segment, a new segment after a reset or jump, far-ahead keyframes held until confirmed.

The edge covariance comes from the growth of the odometry's own covariance where it is usable,
else from :class:`OdometryNoise`.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from airloop_core.geometry import QUAT_TOLERANCE, InvalidPose, as_pose, quat_to_matrix

from .covariance import InvalidCovariance, check_covariance
from .pose3 import from_pose3, to_pose3

__all__ = ["Keyframes", "OdometryNoise"]


@dataclass(frozen=True)
class OdometryNoise:
    """Standard deviations of an odometry edge when the odometry gives no usable covariance.

    sigma_trans = trans_floor_m + trans_per_m * distance;
    sigma_rot = rot_floor_rad + rot_per_m * distance + rot_per_rad * |turned angle|.
    """

    trans_floor_m: float = 0.01
    trans_per_m: float = 0.05
    rot_floor_rad: float = float(np.deg2rad(0.1))
    rot_per_m: float = float(np.deg2rad(0.5))
    rot_per_rad: float = 0.05

    def __post_init__(self):
        for k, v in self.__dict__.items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"OdometryNoise.{k} must be finite and >= 0, got {v!r}")
        if self.trans_floor_m <= 0 or self.rot_floor_rad <= 0:
            raise ValueError("OdometryNoise floors must be > 0 (a zero sigma is a singular noise model)")

    def covariance(self, distance_m: float, angle_rad: float) -> np.ndarray:
        """Diagonal 6x6 covariance in ROS order for a motion of this size."""
        st = self.trans_floor_m + self.trans_per_m * distance_m
        sr = self.rot_floor_rad + self.rot_per_m * distance_m + self.rot_per_rad * abs(angle_rad)
        return np.diag([st * st] * 3 + [sr * sr] * 3)


def _rotation_angle(T: gtsam.Pose3) -> float:
    return float(np.linalg.norm(gtsam.Rot3.Logmap(T.rotation())))


def _rotate_covariance(cov_ros: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A ROS-order covariance about world axes, expressed about the axes of a frame with rotation R."""
    A = np.zeros((6, 6))
    A[:3, :3] = R.T
    A[3:, 3:] = R.T
    return A @ cov_ros @ A.T


class Keyframes:
    """Mixin of :class:`.graph.PoseGraph` (its state is set up there)."""

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def keyframe_ids(self) -> list[int]:
        return list(self._ids)

    def add_keyframe(self, keyframe_id: int, stamp: float, odom_pose, odom_covariance=None, *,
                     reset: bool = False, gap: bool = False) -> int:
        """Add a keyframe with its odometry pose (and, optionally, that pose's 6x6 ROS-order
        covariance about the odometry frame's axes, growing along the run); returns its index.

        The odometry edge from the previous keyframe takes its covariance from the
        growth of ``odom_covariance`` between the two (rotated into the previous
        keyframe's body axes) when both are given and consistent, else from
        :attr:`odometry_noise`. ``reset``: the odometry restarted (no edge to the
        previous keyframe); ``gap``: odometry messages were missing in between.
        """
        kid = int(keyframe_id)
        t = float(stamp)
        if not np.isfinite(t):
            self._reject("keyframe_bad_stamp", f"keyframe {kid} stamp {stamp!r}")
        try:
            pose = as_pose(odom_pose, f"keyframe {kid} pose", quat_tolerance=QUAT_TOLERANCE)
        except InvalidPose as e:
            self._reject("keyframe_bad_pose", str(e))
        self._check_extent(pose, "keyframe_bad_pose", f"keyframe {kid} position")
        if kid in self._index:
            self._reject("keyframe_duplicate", f"keyframe {kid} is already in the graph")
        if self._ids and (kid < self._ids[-1] or t <= self._stamps[-1]):
            self._reject("keyframe_out_of_order",
                         f"keyframe {kid} at {t:.6f} s after keyframe {self._ids[-1]} at {self._stamps[-1]:.6f} s")
        args = (kid, t, pose, odom_covariance, reset, gap)
        held, self._suspect = self._suspect, None
        if held is not None:
            if not self._jumps(held[0], held[1], kid, t):
                self.counts["keyframe_jump_confirmed"] += 1
                self._add_keyframe(*held)
                return self._add_keyframe(*args)
            self.counts["keyframe_jump_refused"] += 1
        # (the first keyframe after a loaded session is a day or a week on, and has nothing of its own
        # session to be judged against)
        if self._ids and not self._session_start and self._jumps(self._ids[-1], self._stamps[-1], kid, t):
            self.counts["keyframe_jump_held"] += 1
            self._suspect = args
            return None
        return self._add_keyframe(*args)

    def _jumps(self, id0: int, t0: float, id1: int, t1: float) -> bool:
        """Whether keyframe (id1, t1) lies implausibly far after (id0, t0), or not after it at all."""
        return not (id0 < id1 <= id0 + self.max_id_jump and t0 < t1 <= t0 + self.max_stamp_jump_s)

    def _add_keyframe(self, kid: int, t: float, pose: np.ndarray, odom_covariance, reset: bool, gap: bool) -> int:
        cov = None
        if odom_covariance is not None:
            raw = np.asarray(odom_covariance, dtype=np.float64)
            if raw.size == 36 and np.all(raw == 0):
                # All zero: the odometry's start (nothing accumulated yet) or "unknown"; only an
                # edge whose other end has a real covariance reads it, as the start.
                cov = np.zeros((6, 6))
            else:
                try:
                    cov = check_covariance(raw, f"keyframe {kid} odometry covariance")
                except InvalidCovariance:
                    self.counts["keyframe_bad_covariance"] += 1
        idx = len(self._ids)
        new_factors: list[tuple] = []
        segment = self._segment[-1] if self._segment else 0
        map_to_odom = self.map_to_odom()
        self._odom.append(pose)  # the edge covariance below reads it; rolled back on error
        try:
            if idx == 0:
                new_factors.append(("prior", 0, 0, pose, self.prior_cov))
                guess = pose
            else:
                prev = idx - 1
                rel = from_pose3(to_pose3(self._odom[prev]).between(to_pose3(pose)))
                dt = t - self._stamps[prev]
                dist = float(np.linalg.norm(rel[:3]))
                angle = _rotation_angle(to_pose3(rel))
                jump = dist > self.max_speed_mps * dt or angle > self.max_turn_rate_rps * dt
                if reset or jump or self._session_start:
                    self.counts["session_start" if self._session_start else
                                "odometry_reset" if reset else "odometry_jump"] += 1
                    segment += 1
                    guess = from_pose3(to_pose3(map_to_odom) * to_pose3(pose))
                    new_factors.append(("prior", idx, idx, guess, self.reset_cov))
                else:
                    edge_cov = self._odometry_edge_covariance(prev, cov, dist, angle)
                    if gap:
                        self.counts["odometry_gap"] += 1
                        edge_cov = edge_cov * self.gap_inflation
                    new_factors.append(("odom", prev, idx, rel, edge_cov))
                    guess = from_pose3(to_pose3(self._pose_estimate(prev)) * to_pose3(rel))
        except BaseException:
            self._odom.pop()
            raise
        self._ids.append(kid)
        self._stamps.append(t)
        self._odom_cov.append(cov)
        self._segment.append(segment)
        self._index[kid] = idx
        self._session_start = False
        values = gtsam.Values()
        values.insert(idx, to_pose3(guess))
        self._commit(new_factors, values)
        self._expire_held(idx)
        self._retry_pending()
        return idx

    def _odometry_edge_covariance(self, prev: int, cov_j, dist: float, angle: float) -> np.ndarray:
        """Covariance of the odometry increment prev -> new, about the new keyframe's body axes.

        Odometry covariances (ROS convention: ``p' = p + dt``, ``R' = Exp(dr) R``, about
        the odometry frame's axes) propagate as ``P_j = F P_i F^T + Q_ij`` with
        ``F = [[I, -[p_j - p_i]x], [0, I]]``; the increment's ``Q_ij`` is what is left.
        GTSAM's between error is a perturbation about the target's body axes:
        ``T_j Exp(xi)`` with ``xi = R_j^T (dt, dr)``.
        """
        cov_i = self._odom_cov[prev]
        model = self.odometry_noise.covariance(dist, angle)
        if cov_i is None or cov_j is None or not np.any(cov_j):
            return model
        d = self._odom[prev + 1][:3] - self._odom[prev][:3] if prev + 1 < len(self._odom) else None
        if d is None:
            raise AssertionError("the new keyframe's pose must be stored before its edge covariance")
        F = np.eye(6)
        F[:3, 3:] = -np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
        growth = cov_j - F @ cov_i @ F.T
        scale = max(float(np.abs(cov_j).max()), 1e-300)
        w, v = np.linalg.eigh(0.5 * (growth + growth.T))
        if w[0] < -1e-3 * scale:  # rounding and axes the odometry does not propagate are tolerated
            self.counts["odometry_covariance_inconsistent"] += 1
            return model
        # A step too small to show in the accumulated covariance still gets the model's floor.
        floor = min(self.odometry_noise.trans_floor_m, self.odometry_noise.rot_floor_rad) ** 2
        growth = (v * np.maximum(w, floor)) @ v.T
        return _rotate_covariance(growth, quat_to_matrix(self._odom[prev + 1][3:]))
