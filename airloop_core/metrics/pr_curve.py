"""Precision-recall curve over all (query, database) pairs with a global threshold.

A pair is predicted a loop closure when ``sim >= t``. For every distinct score
``t`` (descending) of the kept pairs:

    TP(t) = #{positive pairs with sim >= t},   N(t) = #{pairs with sim >= t}
    precision(t) = TP(t) / N(t),               recall(t) = TP(t) / P

with ``P`` the number of kept positive pairs. Equal scores are one group: a
threshold cannot separate them, so a positive tied with a negative is never
counted as reachable at precision 1 (no dependence on sort order).
"""

from __future__ import annotations

import numpy as np

from ._validate import check_inputs


def pr_counts(sim, gt, exclude=None) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Integer form of the curve: ``(tp, n, n_positive, thresholds)``.

    ``tp[k]`` and ``n[k]`` are TP and N at ``thresholds[k]`` (distinct scores,
    descending). Integer counts let callers test precision == 1 exactly.
    Raises ValueError when no positive pair is kept (recall undefined).
    """
    s, g, keep = check_inputs(sim, gt, exclude)
    scores = s[keep]
    labels = g[keep]
    n_pos = int(labels.sum())
    if n_pos == 0:
        raise ValueError("gt has no positive pair (after exclusion): recall is undefined")
    order = np.argsort(-scores, kind="stable")
    scores = scores[order]
    tp_cum = np.cumsum(labels[order], dtype=np.int64)
    # The last element of each run of equal scores closes that threshold group.
    last = np.flatnonzero(np.r_[scores[1:] != scores[:-1], True])
    return tp_cum[last], last.astype(np.int64) + 1, n_pos, scores[last]


def pr_curve(sim, gt, exclude=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(precision, recall, thresholds)``, one entry per distinct score.

    ``thresholds`` are descending, so ``recall`` is non-decreasing. No extra
    (precision=1, recall=0) end point is appended. ``exclude``: None,
    ``'diagonal'`` or a boolean (Q, D) mask (True = ignore the pair).
    """
    tp, n, n_pos, thresholds = pr_counts(sim, gt, exclude)
    return tp / n, tp / n_pos, thresholds
