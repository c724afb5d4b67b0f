"""bench/bench_step.py's pure part: the step ratio paired round by round."""

import math

import pytest

from bench.bench_step import paired_ratio


def test_a_constant_ratio_is_found_whatever_each_rounds_speed():
    # the machine slows both methods alike from round to round: the paired ratio stays exact
    r = paired_ratio([2.4, 4.8, 3.6], [2.0, 4.0, 3.0])
    assert r["mean"] == pytest.approx(1.2) and r["low"] == pytest.approx(1.2) and r["high"] == pytest.approx(1.2)
    assert r["rounds"] == 3


def test_the_ratio_is_the_geometric_mean_and_its_interval_brackets_it():
    r = paired_ratio([1.1, 1.3], [1.0, 1.0])
    assert r["mean"] == pytest.approx(math.sqrt(1.1 * 1.3))
    h = 12.7062 * abs(math.log(1.3) - math.log(1.1)) / math.sqrt(2) / math.sqrt(2)
    assert r["low"] == pytest.approx(r["mean"] * math.exp(-h)) and r["high"] == pytest.approx(r["mean"] * math.exp(h))


def test_one_round_has_no_interval():
    r = paired_ratio([3.0], [2.0])
    assert r["mean"] == pytest.approx(1.5) and math.isnan(r["low"]) and math.isnan(r["high"])
