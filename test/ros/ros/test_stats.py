"""Counters, windowed rates (fake clock) and warn-once drop bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_ros.ros.stats import RateMeter, Stats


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


def test_stamp_gaps_period_survives_heavy_loss_and_jitter():
    from airloop_ros.ros.stats import StampGaps
    g = StampGaps(k=2.5, window=50, history=200)
    assert g.view()["received_ratio"] is None  # nothing known yet
    rng = np.random.default_rng(3)
    t = 100.0
    for _ in range(40):  # 20 Hz with 10 % jitter
        t += 0.05 * (1 + rng.uniform(-0.1, 0.1))
        g.observe(t)
    assert 18 < g.view()["stamp_rate_hz"] < 23 and g.view()["gaps"] == 0
    for i in range(150):  # 4 of every 5 frames lost: the median gap follows the loss, the low quantile does not
        t += 0.25
        g.observe(t)
    v = g.view()
    assert 18 < v["stamp_rate_hz"] < 23 and v["gaps"] == 150 and v["lossy"] and v["received_ratio"] < 0.3
    with pytest.raises(ValueError, match="k > 1"):
        StampGaps(k=1.0)
