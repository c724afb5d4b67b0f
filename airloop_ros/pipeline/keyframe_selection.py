"""Keyframe selection: keep a frame when the camera moved, turned or time passed.

A frame becomes a keyframe when, relative to the last keyframe,

    ||t - t_kf|| >= min_distance_m            (translation, metres)
    or  2 acos(|q . q_kf|) >= min_rotation_deg  (full 3-D rotation angle)
    or  stamp - stamp_kf >= max_interval_s      (time)

and at least ``min_interval_s`` has passed since it (rate cap). The first frame
is always a keyframe. Frames without a pose can only trigger on time; the
motion tests compare against the last keyframe that had a pose.

Ids are a uint64 sequence (0, 1, 2, ...) that never repeats within a run and
continues after a state reload (``next_id`` is saved with the node's state), so
downstream pose graphs can key on them.
"""

from __future__ import annotations

import math

import numpy as np

from airloop_core.checks import require_non_negative
from airloop_core.geometry import as_pose, rotation_angle_deg

__all__ = ["KeyframeSelector"]

_UINT64_MAX = 2**64 - 1


class KeyframeSelector:
    def __init__(
        self,
        min_distance_m: float = 0.5,
        min_rotation_deg: float = 15.0,
        max_interval_s: float = 5.0,
        min_interval_s: float = 0.0,
        next_id: int = 0,
    ):
        require_non_negative(dict(min_distance_m=min_distance_m, min_rotation_deg=min_rotation_deg,
                                  max_interval_s=max_interval_s, min_interval_s=min_interval_s))
        if min_distance_m == 0 and min_rotation_deg == 0 and max_interval_s == 0:
            # All-zero would make every frame a keyframe by accident of config; say so instead.
            raise ValueError("at least one of min_distance_m, min_rotation_deg, max_interval_s must be > 0")
        if not 0 <= int(next_id) <= _UINT64_MAX:
            raise ValueError(f"next_id must fit uint64, got {next_id}")
        self.min_distance_m = float(min_distance_m)
        self.min_rotation_deg = float(min_rotation_deg)
        self.max_interval_s = float(max_interval_s)
        self.min_interval_s = float(min_interval_s)
        self.next_id = int(next_id)
        self._last_stamp: float | None = None
        self._last_pose: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the last keyframe (time jumped back); ids keep counting."""
        self._last_stamp = None
        self._last_pose = None

    @property
    def last_stamp(self) -> float | None:
        return self._last_stamp

    def _moved(self, pose: np.ndarray) -> bool:
        if self._last_pose is None:
            return True
        if self.min_distance_m > 0 and np.linalg.norm(pose[:3] - self._last_pose[:3]) >= self.min_distance_m:
            return True
        return self.min_rotation_deg > 0 and rotation_angle_deg(pose[3:], self._last_pose[3:]) >= self.min_rotation_deg

    def consider(self, stamp: float, pose: np.ndarray | None) -> int | None:
        """Keyframe id when the frame at ``stamp`` (pose or None) is a keyframe, else None.

        Raises ValueError on a non-finite stamp or one older than the last keyframe.
        """
        t = float(stamp)
        if not math.isfinite(t):
            raise ValueError(f"keyframe stamp must be finite, got {stamp}")
        if pose is not None:
            pose = as_pose(pose, "keyframe pose")
        if self._last_stamp is not None:
            dt = t - self._last_stamp
            if dt < 0:
                raise ValueError(f"keyframe stamp {t} is older than the last keyframe {self._last_stamp}")
            if dt < self.min_interval_s:
                return None
            timed = self.max_interval_s > 0 and dt >= self.max_interval_s
            moved = pose is not None and self._moved(pose)
            if not (timed or moved):
                return None
        if self.next_id > _UINT64_MAX:
            raise OverflowError("keyframe id space (uint64) exhausted")
        kid = self.next_id
        self.next_id += 1
        self._last_stamp = t
        if pose is not None:
            self._last_pose = pose.copy()
        return kid

    def state_dict(self) -> dict:
        return {"next_id": self.next_id}

    def load_state_dict(self, d: dict) -> None:
        # Never go back: ids already published in this run must stay unique.
        self.next_id = max(self.next_id, int(d["next_id"]))
