"""Thread-safe counters, sliding-window rates and warn-once bookkeeping for diagnostics."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Callable

__all__ = ["RateMeter", "Stats"]


class RateMeter:
    """Events per second over the last ``window_s`` seconds of a monotonic clock.

    rate = (number of events in (now - window, now]) / window, except while the
    meter is younger than the window, where the elapsed time is the divisor.
    """

    def __init__(self, window_s: float = 5.0, clock: Callable[[], float] = time.monotonic):
        if window_s <= 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.window_s = float(window_s)
        self._clock = clock
        self._start = clock()
        self._events: deque[float] = deque()
        self._lock = threading.Lock()

    def tick(self, n: int = 1) -> None:
        now = self._clock()
        with self._lock:
            self._events.extend([now] * n)
            self._trim(now)

    def _trim(self, now: float) -> None:
        edge = now - self.window_s
        while self._events and self._events[0] <= edge:
            self._events.popleft()

    def rate(self) -> float:
        now = self._clock()
        with self._lock:
            self._trim(now)
            span = min(self.window_s, now - self._start)
            return len(self._events) / span if span > 0 else 0.0


class Stats:
    """Named counters (``count``), drop counters by reason (``drop``) and rates.

    ``drop`` returns True the first time a reason is seen, so the caller logs a
    WARN once per reason and stays quiet afterwards (diagnostics carry the count).
    """

    def __init__(self, window_s: float = 5.0, clock: Callable[[], float] = time.monotonic):
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._drops: Counter[str] = Counter()
        self._rates: dict[str, RateMeter] = {}
        self._window_s = window_s
        self._clock = clock
        self.values: dict[str, object] = {}

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n
            meter = self._rates.get(name)
            if meter is None:
                meter = self._rates[name] = RateMeter(self._window_s, self._clock)
        meter.tick(n)

    def drop(self, reason: str) -> bool:
        with self._lock:
            first = reason not in self._drops
            self._drops[reason] += 1
        return first

    def set(self, name: str, value) -> None:
        with self._lock:
            self.values[name] = value

    def get(self, name: str, default=None):
        with self._lock:
            return self.values.get(name, default)

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def drops(self) -> dict[str, int]:
        with self._lock:
            return dict(self._drops)

    def rate(self, name: str) -> float:
        with self._lock:
            meter = self._rates.get(name)
        return meter.rate() if meter else 0.0

    def snapshot(self) -> dict:
        """Counts, drops, rates and values at one moment (for diagnostics / tests)."""
        with self._lock:
            names = list(self._rates)
            out = {"counts": dict(self._counts), "drops": dict(self._drops), "values": dict(self.values)}
        out["rates"] = {n: self.rate(n) for n in names}
        return out
