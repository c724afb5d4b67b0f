"""Depth images paired with colour images by stamp: a small bounded buffer with its own lock.

The depth callback ``add``s each decoded depth image (metres, NaN where
invalid); the colour callback ``note_image``s each colour stamp; the
verification thread ``take``s the depth of a keyframe's stamp, waiting a
bounded time for a depth that has not arrived yet (the two topics are
separate streams, either may lead). A depth image is paired when a colour
stamp lies within ``tolerance_ns`` of it. No message_filters: this is the
whole synchroniser, sized for the frames the worker and verification lag behind.

The worker ``discard``s the depth of each frame it did not make a keyframe
(most frames), so the buffer holds about the depth of the frames still
queued for the worker and of keyframes waiting for verification, and
``capacity`` is what bounds it when the worker lags: it must cover the image
queue (``depth.buffer_size`` >= ``image.queue_size``), or a keyframe's depth
leaves before its keyframe is described.

Drops (through ``drop(reason, detail)``): ``depth_unmatched`` when a depth
image is evicted and no colour image was ever seen within
tolerance of its stamp (a depth stream without its camera, or clocks apart).
Depth images leaving after their colour image came are not counted: that is
the normal case (most colour frames are not keyframes). Whether a stamp's
depth was evicted for room (``evicted_near``) is remembered for the caller
to count (the verifier's ``depth_evicted``).
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import OrderedDict, deque
from typing import Callable

import numpy as np

__all__ = ["DepthPairing"]


class DepthPairing:
    """``add(stamp_ns, depth)``, ``note_image(stamp_ns)``, ``take(stamp_ns, wait_s) -> depth | None``."""

    def __init__(self, capacity: int, tolerance_ns: int, drop: Callable[[str, str], None]):
        if capacity < 1:
            raise ValueError(f"depth pairing capacity must be >= 1, got {capacity}")
        if tolerance_ns < 0:
            raise ValueError(f"depth pairing tolerance must be >= 0 ns, got {tolerance_ns}")
        self.capacity = int(capacity)
        self.tolerance_ns = int(tolerance_ns)
        self.drop = drop
        self._cond = threading.Condition()
        self._depth: OrderedDict[int, np.ndarray] = OrderedDict()  # stamp -> metres, arrival order
        self._images: deque[int] = deque(maxlen=4 * self.capacity + 64)  # recent colour stamps
        self._evicted: deque[int] = deque(maxlen=4 * self.capacity + 64)  # stamps evicted for room
        self._newest_depth: int | None = None
        self.received = 0  # depth images added so far (a depth stream exists once > 0)

    def __len__(self) -> int:
        with self._cond:
            return len(self._depth)

    def _image_near(self, stamp_ns: int) -> bool:
        return any(abs(s - stamp_ns) <= self.tolerance_ns for s in self._images)

    def add(self, stamp_ns: int, depth: np.ndarray) -> None:
        """A decoded depth image (float32 (H, W) metres, NaN where invalid)."""
        evicted = []
        with self._cond:
            self.received += 1
            self._depth[int(stamp_ns)] = depth
            self._depth.move_to_end(int(stamp_ns))
            while len(self._depth) > self.capacity:
                s = self._depth.popitem(last=False)[0]
                self._evicted.append(s)
                evicted.append(s)
            if self._newest_depth is None or stamp_ns > self._newest_depth:
                self._newest_depth = int(stamp_ns)
            unmatched = [s for s in evicted if not self._image_near(s)]
            self._cond.notify_all()
        for s in unmatched:
            self.drop("depth_unmatched", f"depth image at {s * 1e-9:.3f} s has no colour image within "
                                         f"{self.tolerance_ns * 1e-9:.3f} s")

    def discard(self, stamp_ns: int) -> int:
        """Let go the depth image of ``stamp_ns`` (the nearest within tolerance: a frame that is not a
        keyframe, its depth is not wanted); returns how many left (0 or 1). Only the nearest: with a
        tolerance wider than the frame spacing the next frame's depth is within it too. A depth image
        arriving after this waits until evicted."""
        with self._cond:
            hit = self._nearest(stamp_ns)
            if hit is None:
                return 0
            del self._depth[hit]
        return 1

    def evicted_near(self, stamp_ns: int) -> bool:
        """True when a depth image within tolerance of ``stamp_ns`` was evicted for room."""
        with self._cond:
            return any(abs(s - stamp_ns) <= self.tolerance_ns for s in self._evicted)

    def note_image(self, stamp_ns: int) -> None:
        with self._cond:
            self._images.append(int(stamp_ns))

    def take(self, stamp_ns: int, wait_s: float = 0.0) -> np.ndarray | None:
        """The depth image nearest ``stamp_ns`` within tolerance (removed), or None.

        Waits up to ``wait_s`` while no depth image at or after the stamp has
        arrived yet (the depth may still be on its way); without any depth
        image ever, returns at once (no depth camera: monocular).
        """
        deadline = time.monotonic() + max(0.0, wait_s)
        with self._cond:
            while True:
                hit = self._nearest(stamp_ns)
                if hit is not None:
                    return self._depth.pop(hit)
                newest = self._newest_depth
                remaining = deadline - time.monotonic()
                if newest is None or newest >= stamp_ns + self.tolerance_ns or remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def _nearest(self, stamp_ns: int) -> int | None:
        if not self._depth:
            return None
        stamps = sorted(self._depth)
        k = bisect.bisect_left(stamps, stamp_ns)
        near = [s for s in stamps[max(0, k - 1):k + 1] if abs(s - stamp_ns) <= self.tolerance_ns]
        return min(near, key=lambda s: abs(s - stamp_ns)) if near else None
