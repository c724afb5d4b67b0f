"""Recall at 100% precision, in the two forms that are both called "R@100P".

They differ and must not be mixed in one table:

``recall_at_100p_per_query`` (the reference code's form, what the paper's
tables report): each query row is ranked on its own,

    r_i = #{positives ranked before the first negative in row i} / P_i,
    R   = mean_i r_i   over ALL rows (rows with P_i = 0 count as r_i = 0),

i.e. every query gets its own threshold.

``recall_at_100p_global`` (the classic definition): one threshold for all
pairs; the largest recall on the global PR curve whose precision is exactly 1:

    R = #{positive pairs with sim > max over negative pairs} / P.

Ties: a positive with the same score as a negative cannot be separated from
it, so it is NOT counted in either form (pessimistic, independent of sort
order). Excluded pairs (``exclude``) are neither positives nor negatives.
"""

from __future__ import annotations

import numpy as np

from ._validate import average_rows, check_empty_rows, check_inputs
from .pr_curve import pr_counts


def recall_at_100p_per_query(sim, gt, exclude=None, *, empty_rows: str = "zero") -> float:
    """Per-query recall at 100% precision (reference form), mean over rows.

    ``exclude``: None, ``'diagonal'`` (all-vs-all, the reference evaluation)
    or a boolean (Q, D) mask (True = ignore the pair).
    ``empty_rows``: ``'zero'`` (default, reference behaviour: a row with no
    positive counts as 0 in the mean) or ``'skip'`` (such rows are left out
    of the mean; ValueError if no row has a positive).
    """
    check_empty_rows(empty_rows)
    s, g, keep = check_inputs(sim, gt, exclude)
    pos = keep & g
    neg = keep & ~g
    # A row's leading run of positives = its positives scoring strictly above
    # its best negative (all of them when the row has no negative).
    best_neg = np.where(neg, s, -np.inf).max(axis=1)
    leading = (pos & (s > best_neg[:, None])).sum(axis=1)
    n_pos = pos.sum(axis=1)
    has_pos = n_pos > 0
    per_row = np.divide(leading, n_pos, out=np.zeros(len(n_pos), dtype=np.float64), where=has_pos)
    return average_rows(per_row, has_pos, empty_rows, "recall_at_100p_per_query")


def recall_at_100p_global(sim, gt, exclude=None) -> float:
    """Classic recall at 100% precision: one global threshold over all pairs.

    The largest recall on :func:`pr_curve` with precision exactly 1.0 (0.0
    when the top-scoring group already holds a negative). Raises ValueError
    when no positive pair is kept.
    """
    tp, n, n_pos, _ = pr_counts(sim, gt, exclude)
    exact = tp == n  # integer comparison: precision exactly 1.0
    if not exact.any():
        return 0.0
    # Once a negative is accepted precision stays < 1, so the exact points are
    # a prefix; the last one has the largest recall.
    return float(tp[exact].max() / n_pos)
