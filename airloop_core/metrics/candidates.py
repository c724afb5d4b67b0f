"""Precision and recall of a stream of loop candidates (one best match per query).

An online detector reports, for some queries, its best database match with a
similarity; each report is right or wrong against ground truth. Unlike the
all-pairs metrics, recall counts queries, not pairs: its denominator is the
number of queries that had a true loop to find (``n_loops``, "revisits").

At threshold ``t`` the reports with ``similarity >= t`` are accepted:

    precision(t) = TP(t) / accepted(t),   recall(t) = TP(t) / n_loops

and ``r_at_100p`` is the largest ``recall(t)`` with precision exactly 1 (the
best threshold in hindsight). Ties follow :mod:`.pr_curve`: a right report
tied with a wrong one is not reachable at precision 1.
"""

from __future__ import annotations

import numbers

import numpy as np

from .pr_curve import pr_counts

__all__ = ["candidate_metrics"]


def candidate_metrics(similarity, correct, n_loops: int, threshold: float) -> dict[str, float | int]:
    """``{'predicted', 'tp', 'precision', 'recall', 'r_at_100p'}`` of the reports.

    ``similarity`` (M,) and ``correct`` (M,) bool describe the reports (M may
    be 0). Undefined ratios are NaN: precision with nothing accepted, recall
    and ``r_at_100p`` with ``n_loops == 0``.
    """
    sim = np.asarray(similarity, dtype=np.float64).reshape(-1)
    ok = np.asarray(correct)
    if ok.dtype != bool:
        raise TypeError(f"correct must be boolean, got dtype {ok.dtype}")
    ok = ok.reshape(-1)
    if sim.shape != ok.shape:
        raise ValueError(f"similarity has {sim.size} reports but correct has {ok.size}")
    if not np.all(np.isfinite(sim)):
        raise ValueError("similarity contains NaN/inf")
    if isinstance(n_loops, bool) or not isinstance(n_loops, numbers.Integral) or n_loops < 0:
        raise ValueError(f"n_loops must be a non-negative integer, got {n_loops!r}")
    if not np.isfinite(threshold):
        raise ValueError(f"threshold must be finite, got {threshold}")
    accepted = sim >= threshold
    tp = int((accepted & ok).sum())
    n_acc = int(accepted.sum())
    nan = float("nan")
    if n_loops == 0:
        r100 = nan
    elif not ok.any():
        r100 = 0.0
    else:
        tps, ns, _, _ = pr_counts(sim[None, :], ok[None, :])
        exact = tps == ns  # integer comparison: precision exactly 1
        r100 = float(tps[exact].max() / n_loops) if exact.any() else 0.0
    return {"predicted": n_acc, "tp": tp,
            "precision": tp / n_acc if n_acc else nan,
            "recall": tp / n_loops if n_loops else nan,
            "r_at_100p": r100}
