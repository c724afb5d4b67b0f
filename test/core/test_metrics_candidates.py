"""metrics.candidate_metrics: precision/recall of reported best matches (recall over queries with a loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.metrics import candidate_metrics


def test_hand_worked():
    sim = [0.95, 0.9, 0.8, 0.7]
    ok = np.array([True, False, True, True])
    r = candidate_metrics(sim, ok, n_loops=4, threshold=0.85)
    assert (r["predicted"], r["tp"]) == (2, 1)
    assert r["precision"] == 0.5 and r["recall"] == 0.25
    assert r["r_at_100p"] == 0.25  # 0.95 right, then 0.9 wrong
    r = candidate_metrics(sim, ok, n_loops=4, threshold=0.0)
    assert r["tp"] == 3 and r["precision"] == 0.75 and r["recall"] == 0.75


def test_ties_are_pessimistic_and_order_free():
    sim = [0.9, 0.9, 0.5]
    for ok in ([True, False, True], [False, True, True]):
        assert candidate_metrics(sim, np.array(ok), 3, 0.5)["r_at_100p"] == 0.0


def test_undefined_ratios_are_nan():
    r = candidate_metrics([], np.array([], dtype=bool), n_loops=0, threshold=0.5)
    assert r["predicted"] == 0 and all(math.isnan(r[k]) for k in ("precision", "recall", "r_at_100p"))
    r = candidate_metrics([0.4], np.array([False]), n_loops=2, threshold=0.5)
    assert math.isnan(r["precision"]) and r["recall"] == 0.0 and r["r_at_100p"] == 0.0


def test_bad_input():
    with pytest.raises(TypeError, match="correct must be boolean"):
        candidate_metrics([0.5], [1], 1, 0.5)
    with pytest.raises(ValueError, match="2 reports but correct has 1"):
        candidate_metrics([0.5, 0.6], np.array([True]), 1, 0.5)
    with pytest.raises(ValueError, match="n_loops must be a non-negative integer"):
        candidate_metrics([0.5], np.array([True]), -1, 0.5)
    with pytest.raises(ValueError, match="NaN"):
        candidate_metrics([float("nan")], np.array([True]), 1, 0.5)
