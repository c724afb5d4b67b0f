"""Thread-safe counters, sliding-window rates and warn-once bookkeeping for diagnostics."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Callable

__all__ = ["RateMeter", "StampGaps", "Stats"]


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


class StampGaps:
    """Loss an operator cannot otherwise see: gaps between consecutive image stamps.

    ``observe(stamp_s)`` takes the stamps of accepted images in order. The
    nominal period is a low quantile (``quantile``) of the last ``history``
    gaps: with frames lost, most gaps are multiples of the period, but some
    consecutive frames still arrive, and a median would follow the loss.
    A gap longer than ``k`` nominal periods counts as one gap in the stamps
    and adds ``round(gap / period) - 1`` missing frames. ``received_ratio``:
    over the last ``window`` frames, the intervals received per interval the
    stamps imply (1.0 without loss). Loss that lasts for most of ``history``
    gaps becomes the new nominal period (a camera may really have slowed
    down); the cumulative counters keep what was seen. Not thread-safe: the admission calls it
    under its lock. ``reset()`` after a restart (stamps jumped back).
    ``lossy``: the ratio is below ``WARN_BELOW`` (the diagnostics WARN).
    """

    WARN_BELOW = 0.5

    def __init__(self, k: float = 2.5, window: int = 50, history: int = 200, quantile: float = 0.1,
                 min_gaps: int = 5):
        if k <= 1 or window < 2 or history < 1 or not 0 <= quantile <= 1:
            raise ValueError(f"StampGaps needs k > 1, window >= 2, history >= 1, quantile in [0, 1]; "
                             f"got {k}, {window}, {history}, {quantile}")
        self.k, self.window, self.quantile, self.min_gaps = float(k), int(window), float(quantile), int(min_gaps)
        self._gaps: deque[float] = deque(maxlen=int(history))
        self._recent: deque[float] = deque(maxlen=self.window)
        self.gaps = 0  # cumulative: gaps longer than k periods
        self.missing = 0  # cumulative: frames the stamps say were never received

    def reset(self) -> None:
        self._gaps.clear()
        self._recent.clear()

    def period(self) -> float | None:
        if len(self._gaps) < self.min_gaps:
            return None
        g = sorted(self._gaps)
        return g[min(len(g) - 1, int(self.quantile * len(g)))]

    def observe(self, stamp_s: float) -> None:
        if self._recent:
            gap = stamp_s - self._recent[-1]
            if gap > 0:
                period = self.period()
                if period is not None and period > 0 and gap > self.k * period:
                    self.gaps += 1
                    self.missing += max(0, int(round(gap / period)) - 1)
                self._gaps.append(gap)
        self._recent.append(stamp_s)

    def received_ratio(self) -> float | None:
        period = self.period()
        if period is None or period <= 0 or len(self._recent) < 2:
            return None
        expected = (self._recent[-1] - self._recent[0]) / period
        return min(1.0, (len(self._recent) - 1) / expected) if expected > 0 else None

    def view(self) -> dict:
        period = self.period()
        ratio = self.received_ratio()
        return {"stamp_rate_hz": 1.0 / period if period else 0.0, "gaps": self.gaps, "missing": self.missing,
                "received_ratio": ratio, "lossy": ratio is not None and ratio < self.WARN_BELOW}
