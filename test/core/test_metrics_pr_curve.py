"""metrics.pr_curve: tied scores are one threshold group; equals a brute-force threshold sweep."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.metrics import (
    pr_curve,
    recall_at_100p_global,
)

T, F = True, False


def test_pr_curve_groups_ties():
    # scores 0.9(P) 0.8(P) 0.8(N) 0.5(P), P = 3; thresholds 0.9, 0.8, 0.5:
    #   >= 0.9: TP 1, N 1 -> p 1,   r 1/3
    #   >= 0.8: TP 2, N 3 -> p 2/3, r 2/3
    #   >= 0.5: TP 3, N 4 -> p 3/4, r 1
    sim = np.array([[0.9, 0.8], [0.8, 0.5]])
    gt = np.array([[T, T], [F, T]])
    precision, recall, thr = pr_curve(sim, gt)
    np.testing.assert_allclose(thr, [0.9, 0.8, 0.5])
    np.testing.assert_allclose(precision, [1.0, 2 / 3, 0.75])
    np.testing.assert_allclose(recall, [1 / 3, 2 / 3, 1.0])


def test_pr_curve_matches_bruteforce_threshold_sweep():
    rng = np.random.default_rng(3)
    sim = np.round(rng.random((12, 15)), 1)  # coarse rounding -> many ties
    gt = rng.random((12, 15)) < 0.3
    precision, recall, thr = pr_curve(sim, gt)
    for p, r, t in zip(precision, recall, thr):
        sel = sim >= t
        assert p == pytest.approx(gt[sel].mean())
        assert r == pytest.approx(gt[sel].sum() / gt.sum())
    assert np.all(np.diff(thr) < 0) and np.all(np.diff(recall) >= 0)
    # global R@100P = recall just before the first negative enters, by sweep:
    exact = [r for p, r in zip(precision, recall) if p == 1.0]
    assert recall_at_100p_global(sim, gt) == pytest.approx(max(exact, default=0.0))
