"""Pairwise relation codes stored in the memory's relation matrix S (int8).

``POSITIVE`` (1): the two frames are a loop closure; ``NEGATIVE`` (0): they are
not; ``UNKNOWN`` (-1): not labelled (between thresholds, missing ground truth,
empty slot, or a frame with itself). Only POSITIVE/NEGATIVE are ever sampled.
"""

from __future__ import annotations

import numpy as np

RELATION_DTYPE = np.int8
POSITIVE = np.int8(1)
NEGATIVE = np.int8(0)
UNKNOWN = np.int8(-1)

__all__ = ["RELATION_DTYPE", "POSITIVE", "NEGATIVE", "UNKNOWN"]
