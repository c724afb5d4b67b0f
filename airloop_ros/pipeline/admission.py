"""Input admission: what the ROS callbacks call. Validate, tag, enqueue; never wait.

Images are checked for time order, resized to the model's input size (so the
queue holds small frames only) and queued for the worker with the environment
current at arrival, so an environment switch stays in order with the frames
however full the queue is. Odometry goes into the pose history, whose own lock
the worker's lookups share. Rejected inputs are counted per reason and warned
about once (:meth:`Admission.drop`, which every part uses for its drops).

Refused outright, counted per reason (:class:`InputRejected`): a stamp that is
not positive (0 and negative are no sensor time; a sim clock starting at 0 does
not make a message stamped 0 valid), a frame id or environment name longer
than the database's limits (:data:`~airloop_ros.storage.database.MAX_FRAME_ID_BYTES`,
:data:`~airloop_ros.storage.database.MAX_ENVIRONMENT_BYTES`, UTF-8 bytes).

State: the current environment and the last image stamp, under ``_lock``
(callbacks may run on several executor threads at once).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from airloop_core.rejection import ReasonError
from airloop_ros.pipeline.pose_history import PoseHistory, PoseRejected
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.records import Frame
from airloop_ros.ros.stats import StampGaps, Stats
from airloop_core.images import resize_rgb
from airloop_ros.storage.database import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES, check_name, text_too_long

__all__ = ["Admission", "InputRejected"]


class InputRejected(ReasonError):
    """An input refused by admission (its ``reason`` is the drop counter's key)."""

    REASONS = {
        "stamp_not_positive": "the header stamp is zero or negative",
        "frame_id_too_long": f"header.frame_id is longer than {MAX_FRAME_ID_BYTES} bytes (UTF-8)",
        "environment_name_too_long": f"an environment name is longer than {MAX_ENVIRONMENT_BYTES} bytes (UTF-8)",
        "environment_empty": "an environment name is empty or blank",
    }


def check_environment_name(name) -> str:
    """``name`` when it is a usable environment name; InputRejected naming the limit otherwise."""
    return check_name(name, "environment name", MAX_ENVIRONMENT_BYTES, InputRejected, "environment_empty",
                      "environment_name_too_long")


class Admission:
    """``frames``: the worker's input queue; ``history``: odometry for pose lookups.

    ``input_size`` (h, w) frames are resized to; ``reset_backward_jump_s``: an
    image this much older than the last one is a restart (bag replayed), not
    out-of-order input (0: never).
    """

    def __init__(self, frames: DropOldestQueue, history: PoseHistory, stats: Stats, log,
                 input_size: tuple[int, int], initial_env: str, reset_backward_jump_s: float):
        self.frames = frames
        self.history = history
        self.stats = stats
        self.log = log
        self.input_size = input_size
        self.last_image_mono: float | None = None   # monotonic arrival of the newest image (idle detection)
        self.reset_backward_jump_s = reset_backward_jump_s
        self._lock = threading.Lock()
        self._env = check_environment_name(initial_env)  # environment new frames are tagged with
        self._last_image_stamp: float | None = None
        self.stamp_gaps = StampGaps()  # under _lock

    def drop(self, reason: str, detail: str = "") -> None:
        """Count a dropped/rejected input; WARN the first time a reason occurs."""
        if self.stats.drop(reason):
            self.log.warning(f"dropping input ({reason}): {detail} [further drops of this kind only counted]")

    def submit_pose(self, stamp_ns: int, pose, covariance=None) -> bool:
        """Odometry sample (world <- body) with its 6x6 covariance (36 values, ROS order) when the
        message has one. False when rejected (counted)."""
        self.stats.count("odom")
        if stamp_ns <= 0:
            self.drop("stamp_not_positive", f"odometry stamp {stamp_ns} ns")
            return False
        try:
            if self.history.add(stamp_ns * 1e-9, pose, covariance):
                self.stats.count("odom_resets")
                self.log.warning(f"odometry jumped back to {stamp_ns * 1e-9:.3f} s: pose history reset")
            return True
        except PoseRejected as exc:
            self.drop(exc.reason, str(exc))
        except ValueError as exc:
            self.drop("pose_invalid", str(exc))
        return False

    def reject_image(self, reason: str, detail: str) -> None:
        """An image message that did not decode (counted as received, then dropped)."""
        self.stats.count("images")
        self.drop(reason, detail)

    def submit_image(self, stamp_ns: int, frame_id: str, rgb: np.ndarray) -> bool:
        """Decoded RGB frame; resized here so queues hold model-size frames only."""
        self.stats.count("images")
        self.last_image_mono = time.monotonic()   # even a refused image says the camera is running
        if stamp_ns <= 0:
            self.drop("stamp_not_positive", f"image stamp {stamp_ns} ns")
            return False
        n = text_too_long(frame_id, MAX_FRAME_ID_BYTES)
        if n is not None:
            self.drop("frame_id_too_long", f"frame_id of {n} bytes (UTF-8) or more; the limit is "
                      f"{MAX_FRAME_ID_BYTES} bytes")
            return False
        stamp = stamp_ns * 1e-9
        backwards = ""
        with self._lock:
            last = self._last_image_stamp
            if last is not None and stamp <= last:
                jump = self.reset_backward_jump_s
                if not (jump > 0 and last - stamp >= jump):
                    backwards = f"stamp {stamp:.9f} <= previous {last:.9f}"
            if not backwards:
                if last is not None and stamp <= last:
                    self.stamp_gaps.reset()  # a restart: the gap across it is no loss
                self.stamp_gaps.observe(stamp)
                self._last_image_stamp = stamp
                env = self._env
        if backwards:
            self.drop("image_time_backwards", backwards)
            return False
        small = resize_rgb(rgb, self.input_size)
        dropped = self.frames.put(Frame(int(stamp_ns), frame_id, small, env, time.monotonic()))
        if dropped is not None:
            self.drop("image_queue_full", "frames arrive faster than the worker describes them")
        return True

    def begin_environment(self, name: str) -> tuple[str, bool]:
        """Tag frames received from now on with ``name``: (previous name, unchanged?).

        InputRejected (a ValueError) for an empty or too long name, naming the limit.
        """
        check_environment_name(name)
        with self._lock:
            prev = self._env
            if name == prev:
                return prev, True
            self._env = name
        self.stats.count("environment_switches")
        return prev, False

    def stamp_view(self) -> dict:
        """Stamp gaps of the accepted images (:meth:`StampGaps.view`)."""
        with self._lock:
            return self.stamp_gaps.view()

    @property
    def environment(self) -> str:
        with self._lock:
            return self._env

    def set_environment(self, name: str) -> None:
        """Take ``name`` without counting a switch (a loaded state's environment)."""
        check_environment_name(name)
        with self._lock:
            self._env = name
