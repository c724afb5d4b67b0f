"""Evaluate one environment's test set with the current model.

All-vs-all within the environment (reference evaluation): ``sim = d d^T``
(cosine; descriptors are re-normalised), the diagonal excluded, temporal
neighbours kept. Explicit query-vs-database ground truth (corridor) uses
``sim = q d^T`` with nothing excluded.

Both recall-at-100%-precision forms are returned, named apart:
``per_query`` (reference/paper form; rows without positives count as 0 unless
``empty_rows='skip'``) and ``global`` (one threshold over all pairs). A test
set without any positive pair gives ``None`` for both (an N/A cell, never 0).
"""

from __future__ import annotations

import numpy as np

from airloop_core.metrics import pr_curve, recall_at_100p_global, recall_at_100p_per_query, recall_at_n

PR_POINTS = 100  # PR curves are stored thinned to this many points


def _normalise(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _thin(x: np.ndarray, k: int) -> list[float]:
    if len(x) <= k:
        return [float(v) for v in x]
    pick = np.unique(np.linspace(0, len(x) - 1, k).round().astype(int))
    return [float(v) for v in x[pick]]


def score(sim: np.ndarray, gt: np.ndarray, exclude, *, empty_rows: str = "zero", with_pr: bool = False) -> dict:
    """Metrics of one similarity matrix; ``None`` recalls when gt has no kept positive."""
    keep = np.ones_like(gt, dtype=bool)
    if isinstance(exclude, str) and exclude == "diagonal":
        np.fill_diagonal(keep, False)
    elif exclude is not None:
        keep &= ~np.asarray(exclude, dtype=bool)
    n_pos = int((gt & keep).sum())
    out = {"n_queries": int(gt.shape[0]), "n_db": int(gt.shape[1]), "n_positive_pairs": n_pos,
           "n_queries_with_positive": int((gt & keep).any(axis=1).sum())}
    if n_pos == 0:
        out.update(per_query=None, global_=None, recall_at_1=None, pr=None, na_reason="no positive pair")
        return out
    if not np.isfinite(sim).all():
        # a diverged model (NaN/inf descriptors): an N/A cell that says why, never a number
        out.update(per_query=None, global_=None, recall_at_1=None, pr=None,
                   na_reason=f"descriptors not finite ({int((~np.isfinite(sim)).sum())} NaN/inf "
                             "similarities): the model diverged")
        return out
    out["per_query"] = recall_at_100p_per_query(sim, gt, exclude=exclude, empty_rows=empty_rows)
    out["global_"] = recall_at_100p_global(sim, gt, exclude=exclude)
    out["recall_at_1"] = recall_at_n(sim, gt, (1,), exclude=exclude)[1]
    if with_pr:
        p, r, _ = pr_curve(sim, gt, exclude=exclude)
        out["pr"] = {"precision": _thin(p, PR_POINTS), "recall": _thin(r, PR_POINTS)}
    else:
        out["pr"] = None
    return out


def evaluate_all_vs_all(descriptors: np.ndarray, gt: np.ndarray, **kw) -> dict:
    d = _normalise(descriptors)
    if gt.shape != (len(d), len(d)):
        raise ValueError(f"gt shape {gt.shape} does not match {len(d)} descriptors")
    return score(d @ d.T, gt, "diagonal", **kw)


def evaluate_query_db(query: np.ndarray, db: np.ndarray, gt: np.ndarray, **kw) -> dict:
    q, d = _normalise(query), _normalise(db)
    if gt.shape != (len(q), len(d)):
        raise ValueError(f"gt shape {gt.shape} does not match ({len(q)}, {len(d)}) descriptors")
    return score(q @ d.T, gt, None, **kw)
