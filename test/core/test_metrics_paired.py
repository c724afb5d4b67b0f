"""Paired differences across seeds: the t-interval, NaN seeds, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.metrics.paired import paired_difference, t_quantile_975


def test_interval_matches_the_textbook_formula():
    a, b = [0.50, 0.61, 0.55, 0.58, 0.49], [0.45, 0.50, 0.52, 0.50, 0.47]
    d = np.subtract(a, b)
    r = paired_difference(a, b)
    h = 2.7764 * d.std(ddof=1) / math.sqrt(5)
    assert r.n == 5 and r.skipped == 0
    assert r.mean == pytest.approx(d.mean())
    assert (r.low, r.high) == pytest.approx((d.mean() - h, d.mean() + h))
    assert r.excludes_zero  # every seed favours a


def test_printed_form():
    d = paired_difference([0.3, 0.5], [0.1, 0.2])   # differences 0.2, 0.3: mean 0.25, half-width 12.706 * 0.05
    assert d.interval == "+0.250 [-0.385, +0.885]"
    assert str(d) == "+0.250 [-0.385, +0.885] (n=2)"


def test_a_mixed_sign_difference_is_within_noise():
    r = paired_difference([0.5, 0.4, 0.6], [0.45, 0.5, 0.52])
    assert r.low < 0 < r.high and not r.excludes_zero


def test_nan_seeds_are_left_out_and_counted():
    r = paired_difference([0.5, float("nan"), 0.7], [0.4, 0.3, 0.5])
    assert (r.n, r.skipped) == (2, 1)
    assert r.mean == pytest.approx(0.15)
    one = paired_difference([0.5], [0.4])
    assert one.n == 1 and math.isnan(one.low) and not one.excludes_zero


def test_t_quantile_matches_scipy_beyond_the_table():
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 4, 30, 31, 60, 500):
        assert t_quantile_975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=2e-4)


@pytest.mark.parametrize("bad", [0, -1, 2.5, True])
def test_bad_degrees_of_freedom_are_refused(bad):
    with pytest.raises(ValueError, match="degrees of freedom"):
        t_quantile_975(bad)


def test_unpaired_lengths_are_refused():
    with pytest.raises(ValueError, match="one value per seed"):
        paired_difference([1, 2, 3], [1, 2])
