"""A similarity threshold carried from one descriptor model to another by the share of pairs it passes.

A cosine threshold such as ``retrieval.min_similarity`` is a number on one model's scale: training
moves the scale (a triplet margin lowers the similarities of true loops), so the same number gates
a trained model differently. Over the same pairs of keyframes described by both models, the
threshold ``t`` on the reference model passes the share ``q = mean(s_ref >= t)``; the matched
threshold on the other model is the one that passes the same share (quantile matching):

    t' = the ceil(q n)-th largest of the n similarities s_new   (+inf when q = 0: nothing passes)

So the gate keeps what it means as a share of the candidate pairs, and roughly the verification
work it admits, whatever the scale. It is invariant to any increasing transform of the similarities.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["matched_threshold"]


def matched_threshold(reference_sims, sims, reference_threshold: float) -> float:
    """The threshold on ``sims`` passing the share of pairs ``reference_threshold`` passes on ``reference_sims``.

    ``reference_sims[i]`` and ``sims[i]`` are the same pair under the two models.
    """
    ref = np.asarray(reference_sims, dtype=np.float64).ravel()
    new = np.asarray(sims, dtype=np.float64).ravel()
    if ref.shape != new.shape:
        raise ValueError(f"matched_threshold: {ref.size} reference similarities for {new.size} pairs")
    if ref.size == 0:
        raise ValueError("matched_threshold: no pairs")
    if not (np.isfinite(ref).all() and np.isfinite(new).all()):
        raise ValueError("matched_threshold: similarities must be finite")
    if not math.isfinite(reference_threshold):
        raise ValueError(f"matched_threshold: reference_threshold must be finite, got {reference_threshold!r}")
    passed = int(np.count_nonzero(ref >= reference_threshold))
    if passed == 0:
        return math.inf
    return float(np.sort(new)[::-1][passed - 1])
