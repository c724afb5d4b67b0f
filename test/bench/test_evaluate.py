"""airloop_bench.evaluate: N/A cells say why; a diverged model never becomes a number."""

from __future__ import annotations

import numpy as np

from airloop_bench.evaluate import evaluate_all_vs_all


def _gt(n: int) -> np.ndarray:
    gt = np.zeros((n, n), dtype=bool)
    for i in range(n - 1):  # neighbours are the same place
        gt[i, i + 1] = gt[i + 1, i] = True
    return gt


def test_finite_descriptors_give_recall():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(3, 8))
    d = np.repeat(base, 2, axis=0) + 1e-3 * rng.normal(size=(6, 8))  # pairs (0,1) (2,3) (4,5)
    gt = np.zeros((6, 6), dtype=bool)
    for a in (0, 2, 4):
        gt[a, a + 1] = gt[a + 1, a] = True
    out = evaluate_all_vs_all(d, gt)
    assert out["per_query"] == 1.0 and out["global_"] == 1.0 and "na_reason" not in out


def test_diverged_descriptors_are_na_with_reason():
    d = np.ones((5, 4))
    d[2, 1] = np.nan
    out = evaluate_all_vs_all(d, _gt(5))
    assert out["per_query"] is None and out["global_"] is None and out["recall_at_1"] is None
    assert "diverged" in out["na_reason"] and "9 NaN/inf" in out["na_reason"]


def test_no_positive_is_na_with_reason():
    out = evaluate_all_vs_all(np.eye(4), np.zeros((4, 4), dtype=bool))
    assert out["per_query"] is None and out["na_reason"] == "no positive pair"
