"""Exact search: a brute-force scan of the stored vectors.

A numpy matrix-vector product, which is faster single-threaded than
``faiss.IndexFlatIP``. It is also the approximate search's fallback when
too few eligible entries come back from the structure.
"""

from __future__ import annotations

import numpy as np


def top(s: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest of s, best first."""
    if k < len(s):
        part = np.argpartition(-s, k - 1)[:k]
        return part[np.argsort(-s[part], kind="stable")]
    return np.argsort(-s, kind="stable")


def exact_search(vecs: np.ndarray, q: np.ndarray, k: int, cut: int, mask):
    """(similarities, positions) of the k best eligible rows of ``vecs`` (the stored vectors, insertion
    order; eligible as :func:`~airloop_core.index.exclusion.eligible` says)."""
    if mask is None:
        s = vecs[:cut] @ q
        t = top(s, k)
        return s[t], t
    s = vecs @ q
    s[~mask] = -np.inf
    t = top(s, k)
    return s[t], t
