"""Bounded odometry history with pose look-up at image stamps.

Odometry and camera run on separate clocks and rates, so an image's pose is
interpolated between the two odometry samples around its stamp (linear
position, slerp orientation: :func:`airloop_core.geometry.interpolate_pose`).
A stamp just outside the history (within ``tolerance_s`` of its first or last
sample) takes that nearest sample; anything further away has no pose.

Each sample may carry the odometry's 6x6 pose covariance (nav_msgs/Odometry
has one, ROS order x y z rot_x rot_y rot_z; PoseStamped has none). A look-up
returns the covariance of the sample it takes the pose from, or, between two
samples, their element-wise linear interpolation with the position's weight
(a convex combination of covariances is one; the odometry's covariance grows
smoothly between its messages). When either bracketing sample has none, the
look-up has none. All-zero covariances ("unknown" in ROS) pass through as they are.

Samples are validated on the way in; each rejection raises
:class:`PoseRejected` with a ``reason`` from :data:`REASONS`.
Thread-safe: the odometry callback adds while the worker looks up.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from airloop_core.checks import require_non_negative
from airloop_core.geometry import InvalidPose, as_pose, interpolate_pose
from airloop_core.rejection import ReasonError

__all__ = ["REASONS", "PoseRejected", "PoseLookup", "PoseHistory"]

REASONS = {
    "pose_non_finite": "position or quaternion contains NaN/inf",
    "pose_bad_quaternion": "quaternion norm differs from 1 by more than the tolerance",
    "pose_time_backwards": "stamp is not newer than the previous odometry sample",
    "pose_bad_stamp": "stamp is NaN/inf",
    "pose_bad_covariance": "covariance is not 36 finite values of a symmetric matrix with non-negative variances",
}


class PoseRejected(ReasonError):
    """An odometry sample refused by :meth:`PoseHistory.add`; ``reason`` is a key of REASONS."""

    REASONS = REASONS


@dataclass(frozen=True)
class PoseLookup:
    """Result of :meth:`PoseHistory.lookup`.

    ``status``: ``"interpolated"`` (between two samples), ``"nearest"`` (within
    tolerance of the history's end), ``"pending"`` (newer than every sample but
    odometry may still arrive), ``"gap"`` (bracketing samples too far apart),
    ``"no_pose"`` (outside the history). ``covariance``: the pose's 6x6
    covariance (module docstring), None when the samples carry none or there is no pose.
    """

    pose: np.ndarray | None
    status: str
    covariance: np.ndarray | None = None


class PoseHistory:
    """The last ``max_samples`` odometry poses, strictly increasing in time.

    Parameters
    ----------
    max_samples: ring size (oldest dropped first).
    tolerance_s: how far outside the history a stamp may be and still take the
        nearest sample.
    max_gap_s: bracketing samples further apart than this do not interpolate
        (an odometry dropout would otherwise invent a straight-line path).
    quat_tolerance: ``| |q| - 1 |`` up to this is normalised away; beyond it the
        sample is refused (a broken estimator, not rounding).
    reset_backward_jump_s: a stamp this much older than the newest sample is
        taken as a restart (bag replayed again, simulator reset): the history is
        cleared and the sample accepted. Smaller backward steps are refused.
        ``0`` disables the reset.
    """

    def __init__(
        self,
        max_samples: int = 2000,
        tolerance_s: float = 0.1,
        max_gap_s: float = 1.0,
        quat_tolerance: float = 0.01,
        reset_backward_jump_s: float = 5.0,
    ):
        if max_samples < 2:
            raise ValueError(f"max_samples must be >= 2, got {max_samples}")
        require_non_negative(dict(tolerance_s=tolerance_s, max_gap_s=max_gap_s, quat_tolerance=quat_tolerance,
                                  reset_backward_jump_s=reset_backward_jump_s))
        self.max_samples = int(max_samples)
        self.tolerance_s = float(tolerance_s)
        self.max_gap_s = float(max_gap_s)
        self.quat_tolerance = float(quat_tolerance)
        self.reset_backward_jump_s = float(reset_backward_jump_s)
        self._times: deque[float] = deque(maxlen=self.max_samples)
        self._poses: deque[np.ndarray] = deque(maxlen=self.max_samples)
        self._covs: deque[np.ndarray | None] = deque(maxlen=self.max_samples)
        self._cond = threading.Condition()
        self.resets = 0

    def __len__(self) -> int:
        with self._cond:
            return len(self._times)

    @property
    def latest_stamp(self) -> float | None:
        with self._cond:
            return self._times[-1] if self._times else None

    def clear(self) -> None:
        with self._cond:
            self._times.clear()
            self._poses.clear()
            self._covs.clear()

    def validate(self, pose) -> np.ndarray:
        """Finite 7-vector with its quaternion normalised (:func:`airloop_core.geometry.as_pose`).

        A wrong shape is a caller bug (ValueError); bad values from the sender are PoseRejected.
        """
        try:
            return as_pose(pose, "odometry pose", quat_tolerance=self.quat_tolerance)
        except InvalidPose as exc:
            if exc.reason == "pose_shape":
                raise
            raise PoseRejected(exc.reason, exc.detail) from None

    @staticmethod
    def validate_covariance(covariance) -> np.ndarray | None:
        """None, or a (6, 6) float64 copy of 36 values (row-major, ROS order).

        Refused (PoseRejected ``pose_bad_covariance``): another size, NaN/inf, a
        negative variance or an asymmetric matrix: a sender that broken would
        give the backend a wrong noise model. Positive definiteness is the
        backend's check (it also accepts all zeros as unknown).
        """
        if covariance is None:
            return None
        c = np.array(covariance, dtype=np.float64)
        if c.size != 36:
            raise PoseRejected("pose_bad_covariance", f"covariance has {c.size} values, expected 36 (6x6)")
        c = c.reshape(6, 6)
        if not np.all(np.isfinite(c)):
            raise PoseRejected("pose_bad_covariance", "covariance contains NaN/inf")
        if np.any(np.diag(c) < 0):
            raise PoseRejected("pose_bad_covariance", f"negative variance on the diagonal {np.diag(c)}")
        if not np.allclose(c, c.T, rtol=1e-6, atol=1e-12):
            raise PoseRejected("pose_bad_covariance", "covariance is not symmetric")
        return c

    def add(self, stamp: float, pose, covariance=None) -> bool:
        """Append a sample (``covariance``: 36 values or 6x6, or None); returns True when it
        reset the history (large backward jump)."""
        t = float(stamp)
        if not np.isfinite(t):
            raise PoseRejected("pose_bad_stamp", f"stamp {stamp}")
        p = self.validate(pose)
        cov = self.validate_covariance(covariance)
        reset = False
        with self._cond:
            if self._times and t <= self._times[-1]:
                back = self._times[-1] - t
                if self.reset_backward_jump_s > 0 and back >= self.reset_backward_jump_s:
                    self._times.clear()
                    self._poses.clear()
                    self._covs.clear()
                    self.resets += 1
                    reset = True
                else:
                    raise PoseRejected(
                        "pose_time_backwards", f"stamp {t:.9f} <= previous {self._times[-1]:.9f}"
                    )
            self._times.append(t)
            self._poses.append(p)
            self._covs.append(cov)
            self._cond.notify_all()
        return reset

    def wait_until(self, stamp: float, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` until a sample at or after ``stamp`` exists."""
        with self._cond:
            return self._cond.wait_for(
                lambda: bool(self._times) and self._times[-1] >= stamp, timeout=max(0.0, timeout_s)
            )

    def _sample(self, i: int, status: str) -> PoseLookup:
        cov = self._covs[i]
        return PoseLookup(self._poses[i].copy(), status, None if cov is None else cov.copy())

    def lookup(self, stamp: float) -> PoseLookup:
        """Pose (and covariance) at ``stamp`` (see :class:`PoseLookup` for the statuses)."""
        t = float(stamp)
        with self._cond:
            if not self._times or not np.isfinite(t):
                return PoseLookup(None, "no_pose")
            t0, t1 = self._times[0], self._times[-1]
            if t > t1:
                if t - t1 <= self.tolerance_s:
                    return self._sample(len(self._times) - 1, "nearest")
                return PoseLookup(None, "pending")
            if t < t0:
                if t0 - t <= self.tolerance_s:
                    return self._sample(0, "nearest")
                return PoseLookup(None, "no_pose")
            times = np.fromiter(self._times, dtype=np.float64, count=len(self._times))
            i = int(np.searchsorted(times, t, side="right")) - 1
            if times[i] == t or i == len(times) - 1:
                return self._sample(i, "interpolated")
            if times[i + 1] - times[i] > self.max_gap_s:
                # Across a dropout: a sample close enough to the stamp still serves.
                if t - times[i] <= self.tolerance_s:
                    return self._sample(i, "nearest")
                if times[i + 1] - t <= self.tolerance_s:
                    return self._sample(i + 1, "nearest")
                return PoseLookup(None, "gap")
            pair = np.stack([self._poses[i], self._poses[i + 1]])
            c0, c1 = self._covs[i], self._covs[i + 1]
        cov = None
        if c0 is not None and c1 is not None:
            w = (t - times[i]) / (times[i + 1] - times[i])
            cov = (1.0 - w) * c0 + w * c1
        return PoseLookup(interpolate_pose(t, times[i:i + 2], pair), "interpolated", cov)
