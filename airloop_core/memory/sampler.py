"""Triplet sampling from the similarity-aware memory (paper Sec. IV-B)."""

from __future__ import annotations

import json

import numpy as np

from .relations import NEGATIVE, POSITIVE

__all__ = ["TripletSampler"]


def _kth_true(rows: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Column of the k-th (0-based) True in each row of a bool matrix."""
    return np.argmax(np.cumsum(rows, axis=1) > k[:, None], axis=1)


class TripletSampler:
    """Draw (anchor, positive, negative) slot triplets from a SimilarityMemory.

    Anchors are uniform, with replacement, among the slots having at least one
    POSITIVE and one NEGATIVE relation; each anchor's positive and negative are
    uniform among its POSITIVE / NEGATIVE slots. With ``negative_pool`` k > 1,
    :meth:`draw` gives each anchor k candidate negatives (uniform, with
    replacement) for a miner to choose from (:mod:`.mining`); ``sample`` then
    takes the first. UNKNOWN pairs are never drawn
    and since ``S[i, i] = UNKNOWN`` an anchor is never its own positive (the
    reference code's quirk). Draws come from a seeded ``numpy`` PCG64 Generator:
    the same seed and the same memory give the same triplets, and
    ``state_dict()`` captures the RNG for a bit-exact resume.
    """

    def __init__(self, seed: int = 0, triplets_per_step: int = 4, negative_pool: int = 1):
        if int(triplets_per_step) != triplets_per_step or triplets_per_step < 1:
            raise ValueError(f"triplets_per_step must be a positive integer, got {triplets_per_step}")
        if isinstance(negative_pool, bool) or int(negative_pool) != negative_pool or negative_pool < 1:
            raise ValueError(f"negative_pool must be a positive integer, got {negative_pool!r}")
        self.seed = int(seed)
        self.triplets_per_step = int(triplets_per_step)
        self.negative_pool = int(negative_pool)
        self._rng = np.random.Generator(np.random.PCG64(self.seed))

    def valid_anchors(self, memory) -> np.ndarray:
        """Slots with >= 1 positive and >= 1 negative."""
        return np.nonzero((memory.positive_counts > 0) & (memory.negative_counts > 0))[0]

    def sample(self, memory, n: int | None = None):
        """``n`` (default ``triplets_per_step``) triplets as three int64 slot arrays, or None.

        None when no slot has both a positive and a negative (e.g. an empty or
        young memory); then no random numbers are consumed.
        """
        drawn = self.draw(memory, n)
        return None if drawn is None else (drawn[0], drawn[1], drawn[2][:, 0])

    def draw(self, memory, n: int | None = None):
        """``n`` anchors and positives (int64 slots) and each anchor's ``negative_pool`` candidate
        negatives, an (n, negative_pool) int64 array; None as for :meth:`sample`. With a pool of 1
        the draws are exactly :meth:`sample`'s."""
        n = self.triplets_per_step if n is None else int(n)
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        cand = self.valid_anchors(memory)
        if cand.size == 0:
            return None
        anchors = cand[self._rng.integers(0, cand.size, size=n)]
        rel = memory.relations[anchors]  # (n, size) rows of the anchors
        kp = self._rng.integers(0, memory.positive_counts[anchors])
        positives = _kth_true(rel == POSITIVE, kp)
        counts = memory.negative_counts[anchors]
        if self.negative_pool == 1:
            negatives = _kth_true(rel == NEGATIVE, self._rng.integers(0, counts))[:, None]
        else:
            kn = self._rng.integers(0, counts[:, None], size=(n, self.negative_pool))
            order = np.cumsum(rel == NEGATIVE, axis=1)          # (n, size): negatives up to each slot
            negatives = np.stack([np.searchsorted(order[i], kn[i], side="right") for i in range(n)])
        return anchors.astype(np.int64), positives.astype(np.int64), negatives.astype(np.int64)

    def state_dict(self) -> dict:
        """Plain-Python state (seed, triplets_per_step, RNG state as a JSON string)."""
        return {
            "seed": self.seed,
            "triplets_per_step": self.triplets_per_step,
            "rng_state": json.dumps(self._rng.bit_generator.state),
        }

    def load_state_dict(self, sd: dict) -> None:
        for k in ("seed", "triplets_per_step", "rng_state"):
            if k not in sd:
                raise KeyError(f"sampler state_dict is missing {k!r}")
        state = json.loads(str(sd["rng_state"]))
        if state.get("bit_generator") != "PCG64":
            raise ValueError(f"sampler rng_state must be a PCG64 state, got {state.get('bit_generator')!r}")
        bg = np.random.PCG64()
        bg.state = state
        self.seed = int(sd["seed"])
        self.triplets_per_step = int(sd["triplets_per_step"])
        self._rng = np.random.Generator(bg)
