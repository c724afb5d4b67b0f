"""Counters, windowed rates (fake clock) and warn-once drop bookkeeping."""

from __future__ import annotations

import pytest

from airloop_ros.stats import RateMeter, Stats


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_rate_meter_window():
    c = FakeClock()
    m = RateMeter(window_s=2.0, clock=c)
    c.t = 0.5
    m.tick(3)
    c.t = 1.0
    assert m.rate() == pytest.approx(3 / 1.0)  # younger than the window: divide by age
    c.t = 2.0
    m.tick()
    assert m.rate() == pytest.approx(4 / 2.0)
    c.t = 2.6  # the ticks at 0.5 left the (0.6, 2.6] window
    assert m.rate() == pytest.approx(1 / 2.0)
    with pytest.raises(ValueError):
        RateMeter(0)


def test_stats_counts_drops_values_snapshot():
    c = FakeClock()
    s = Stats(window_s=1.0, clock=c)
    assert s.drop("truncated") is True
    assert s.drop("truncated") is False
    assert s.drop("zero_size") is True
    c.t = 0.2
    s.count("images", 4)
    s.set("loss", 0.25)
    c.t = 1.0
    snap = s.snapshot()
    assert snap["drops"] == {"truncated": 2, "zero_size": 1}
    assert snap["counts"] == {"images": 4}
    assert snap["rates"]["images"] == pytest.approx(4 / 0.8)  # meter born at the first count (0.2)
    assert snap["values"]["loss"] == 0.25 and s.get("missing", 7) == 7
    assert s.rate("never") == 0.0
