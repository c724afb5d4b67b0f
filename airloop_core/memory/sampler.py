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
    uniform among its POSITIVE / NEGATIVE slots. UNKNOWN pairs are never drawn
    and since ``S[i, i] = UNKNOWN`` an anchor is never its own positive (the
    reference code's quirk). Draws come from a seeded ``numpy`` PCG64 Generator:
    the same seed and the same memory give the same triplets, and
    ``state_dict()`` captures the RNG for a bit-exact resume.
    """

    def __init__(self, seed: int = 0, triplets_per_step: int = 4):
        if int(triplets_per_step) != triplets_per_step or triplets_per_step < 1:
            raise ValueError(f"triplets_per_step must be a positive integer, got {triplets_per_step}")
        self.seed = int(seed)
        self.triplets_per_step = int(triplets_per_step)
        self._rng = np.random.Generator(np.random.PCG64(self.seed))

    def valid_anchors(self, memory) -> np.ndarray:
        """Slots with >= 1 positive and >= 1 negative."""
        return np.nonzero((memory.positive_counts > 0) & (memory.negative_counts > 0))[0]

    def sample(self, memory, n: int | None = None):
        """``n`` (default ``triplets_per_step``) triplets as three int64 slot arrays, or None.

        None when no slot has both a positive and a negative (e.g. an empty or
        young memory); then no random numbers are consumed.
        """
        n = self.triplets_per_step if n is None else int(n)
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        cand = self.valid_anchors(memory)
        if cand.size == 0:
            return None
        anchors = cand[self._rng.integers(0, cand.size, size=n)]
        rel = memory.relations[anchors]  # (n, size) rows of the anchors
        kp = self._rng.integers(0, memory.positive_counts[anchors])
        kn = self._rng.integers(0, memory.negative_counts[anchors])
        positives = _kth_true(rel == POSITIVE, kp)
        negatives = _kth_true(rel == NEGATIVE, kn)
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
