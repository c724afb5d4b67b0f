"""Recall@N: fraction of queries with a true match among their N best candidates.

For query row i with kept positives, the pessimistic rank of its best positive
is ``1 + #{kept negatives j with sim_ij >= max positive score}`` (a negative
tied with the best positive counts as ranked before it, so the result does not
depend on sort order). Query i is a hit at N when that rank <= N.

    recall@N = #{hit queries} / #{queries counted}
"""

from __future__ import annotations

import numbers

import numpy as np

from ._validate import average_rows, check_empty_rows, check_inputs


def recall_at_n(sim, gt, ns=(1, 5, 10), exclude=None, *, empty_rows: str = "skip") -> dict[int, float]:
    """Return ``{N: recall@N}`` for every N in ``ns`` (positive integers).

    ``empty_rows``: ``'skip'`` (default, the usual place-recognition
    convention: queries without any true match are not counted) or ``'zero'``
    (they count as misses). ``exclude`` as for the other metrics.
    """
    check_empty_rows(empty_rows)
    if isinstance(ns, numbers.Integral):
        ns = (ns,)
    ns = tuple(ns)
    if not ns:
        raise ValueError("ns is empty: give at least one N")
    for n in ns:
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
            raise ValueError(f"every N in ns must be a positive integer, got {n!r}")
    s, g, keep = check_inputs(sim, gt, exclude)
    pos = keep & g
    neg = keep & ~g
    has_pos = pos.any(axis=1)
    best_pos = np.where(pos, s, -np.inf).max(axis=1)
    rank = 1 + (neg & (s >= best_pos[:, None])).sum(axis=1)
    return {
        int(n): average_rows((rank <= n).astype(np.float64), has_pos, empty_rows, "recall_at_n")
        for n in ns
    }
