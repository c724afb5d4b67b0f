"""A bounded FIFO that drops its oldest *droppable* item when full.

Callbacks must never block, so a burst faster than the worker overflows the
queue; dropping the oldest frame keeps latency bounded (the newest frames are
the ones a loop closure is still useful for). Control items may be put with
``droppable=False``: they are never dropped and do not count towards the
bound, so their order relative to the frames is kept.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

__all__ = ["DropOldestQueue"]


class DropOldestQueue:
    def __init__(self, maxlen: int):
        if int(maxlen) < 1:
            raise ValueError(f"queue maxlen must be >= 1, got {maxlen}")
        self.maxlen = int(maxlen)
        self._items: deque[tuple[bool, Any]] = deque()
        self._droppable = 0
        self._cond = threading.Condition()
        self._closed = False

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def put(self, item, droppable: bool = True):
        """Append ``item``; returns the item dropped to make room, or None."""
        dropped = None
        with self._cond:
            if droppable and self._droppable >= self.maxlen:
                for i, (d, old) in enumerate(self._items):
                    if d:
                        del self._items[i]
                        self._droppable -= 1
                        dropped = old
                        break
            self._items.append((droppable, item))
            self._droppable += int(droppable)
            self._cond.notify()
        return dropped

    def get(self, timeout: float | None = None):
        """Oldest item, or None after ``timeout`` seconds / once closed and empty."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout=timeout):
                return None
            if not self._items:
                return None
            droppable, item = self._items.popleft()
            self._droppable -= int(droppable)
            return item

    def drain(self) -> list:
        """Every item now queued, oldest first (non-blocking)."""
        with self._cond:
            out = [it for _, it in self._items]
            self._items.clear()
            self._droppable = 0
            return out

    def close(self) -> None:
        """Wake every waiter; later ``get`` calls return what is left, then None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
