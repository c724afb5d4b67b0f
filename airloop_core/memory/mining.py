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

__all__ = ["StepPool", "hardest_candidates"]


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


class StepPool:
    """One step's draw (anchors, positives, each anchor's candidate negatives) and what mining needs of
    the memory, copied under the memory lock so that the model's work runs without it (the learner's step)."""

    def __init__(self, memory, drawn) -> None:
        self.anchors, self.positives, cands = drawn
        self.cands = cands
        self.mined = cands.shape[1] > 1
        if not self.mined:
            self.slots = np.concatenate([self.anchors, self.positives, cands[:, 0]])
            self.items = memory.items(self.slots)
            return
        self.slots = np.unique(np.concatenate([self.anchors, self.positives, cands.ravel()]))
        self.item_of = {int(s): k for k, s in enumerate(self.slots)}
        self.items = memory.items(self.slots)
        self.ids = memory.ids[self.slots].copy()
        self.desc = memory.descriptors(self.slots)
        self.fresh: dict[int, np.ndarray] = {}   # slot -> descriptor computed this step

    def _rows(self, slots: np.ndarray) -> np.ndarray:
        return np.array([self.item_of[int(s)] for s in np.asarray(slots).reshape(-1)], np.int64)

    def items_of(self, slots: np.ndarray) -> np.ndarray:
        return self.items if not self.mined else self.items[self._rows(slots)]

    def triplet_slots(self, describe) -> np.ndarray:
        """The step's 3n slots: the anchors, the positives, then each anchor's negative (with a pool,
        the hardest candidate; ``describe(items)`` computes the descriptors the memory lacks)."""
        if not self.mined:
            return self.slots
        n, k = self.cands.shape
        need = np.unique(np.concatenate([self.anchors, self.cands.ravel()]))
        rows = self._rows(need)
        missing = rows if self.desc is None else rows[~np.isfinite(self.desc[rows]).all(axis=1)]
        if missing.size:
            d = describe(self.items[missing])
            if self.desc is None:
                self.desc = np.full((len(self.slots), d.shape[1]), np.nan, np.float32)
            self.desc[missing] = d
            self.fresh.update({int(self.slots[r]): d[j] for j, r in enumerate(missing)})
        a = self.desc[self._rows(self.anchors)]
        c = self.desc[self._rows(self.cands)].reshape(n, k, -1)
        pick = hardest_candidates(a, c)
        return np.concatenate([self.anchors, self.positives, self.cands[np.arange(n), pick]])

    def learned(self, slots: np.ndarray, descriptors) -> None:
        """The step's own descriptors (before its update) are the newest of its items."""
        d = descriptors.float().cpu().numpy()   # a torch tensor of the step
        self.fresh.update({int(s): d[j] for j, s in enumerate(slots)})

    def keep(self, memory) -> None:
        """Hand the descriptors computed this step to the memory (slots still holding the same frame)."""
        if not self.fresh:
            return
        slots = np.fromiter(self.fresh, np.int64, len(self.fresh))
        d = np.stack([self.fresh[int(s)] for s in slots])
        ok = np.isfinite(d).all(axis=1)   # a diverged step's NaN is not kept (nor raised in the step)
        if ok.any():
            memory.set_descriptors(slots[ok], self.ids[self._rows(slots[ok])], d[ok])
