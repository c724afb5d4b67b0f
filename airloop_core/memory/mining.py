"""Hard-negative mining: of a few negatives drawn for an anchor, train on the one most like it.

The sampler draws k candidate negatives per anchor, uniform among its NEGATIVE slots
(``TripletSampler(negative_pool=k)``); the triplet trains on the candidate whose descriptor is
closest to the anchor's:

    n* = argmax_{c in pool(a)} cos(d_a, d_c)

Why: uniform negatives of one site are mostly easy, another place that already looks different,
so ``max(0, cos(a, n) - cos(a, p) + margin)`` is zero for them and the step learns nothing from
them. The confusable places are the ones retrieval gets wrong. The hardest of a small random pool
rather than of all negatives (NetVLAD mines from a sampled pool too): one wrong label or one
outlier cannot take every step, and only k descriptors per anchor are needed.

The descriptors are the memory's cached ones (``SimilarityMemory.set_descriptors``): the learner
refreshes a step's items with the step's own descriptors and computes those of slots that have
none when they are drawn, so a cached descriptor is at most as old as the last step that used it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["hardest_candidates"]


def hardest_candidates(anchors: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Column of the candidate most similar to its anchor, per row.

    ``anchors`` (n, D) and ``candidates`` (n, k, D) unit descriptors (cosine = dot product).
    A candidate or anchor with a NaN descriptor counts as unknown: a row whose anchor or every
    candidate is unknown gets column 0 (the uniform draw); unknown candidates are never chosen
    over known ones. Ties go to the lowest column.
    """
    a = np.asarray(anchors, np.float32)
    c = np.asarray(candidates, np.float32)
    if a.ndim != 2 or c.ndim != 3 or c.shape[0] != a.shape[0] or c.shape[2] != a.shape[1]:
        raise ValueError(f"hardest_candidates needs anchors (n, D) and candidates (n, k, D), got {a.shape}, {c.shape}")
    sims = np.einsum("nkd,nd->nk", c, a)
    sims[~np.isfinite(sims)] = -np.inf
    best = np.argmax(sims, axis=1)
    best[~np.isfinite(sims.max(axis=1, initial=-np.inf))] = 0
    return best.astype(np.int64)
