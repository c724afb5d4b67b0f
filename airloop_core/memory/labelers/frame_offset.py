"""Sequence-index labels (Nordland-style ground truth)."""

from __future__ import annotations

import numpy as np

from ..frame_meta import FrameMeta, StoredMeta
from ..relations import NEGATIVE, POSITIVE, UNKNOWN
from .base import Labeler

__all__ = ["FrameOffsetLabeler"]


class FrameOffsetLabeler(Labeler):
    """Label a pair by the index difference ``d = index_b - index_a``.

    positive iff |d| <= pos_offset, negative iff |d| >= neg_offset, else unknown;
    unknown when either frame has no index. Defaults are the reference's Nordland
    training labels (positive |d| <= 4, negative |d| >= 5); its test labels use
    |d| <= 2 (the paper says 3).
    """

    def __init__(self, pos_offset: int = 4, neg_offset: int = 5):
        if int(pos_offset) != pos_offset or int(neg_offset) != neg_offset:
            raise ValueError(f"FrameOffsetLabeler offsets must be integers, got {pos_offset}, {neg_offset}")
        if pos_offset < 0:
            raise ValueError(f"FrameOffsetLabeler pos_offset must be >= 0, got {pos_offset}")
        if neg_offset <= pos_offset:
            raise ValueError(
                f"FrameOffsetLabeler neg_offset={neg_offset} must be > pos_offset={pos_offset}"
            )
        self.pos_offset = int(pos_offset)
        self.neg_offset = int(neg_offset)

    def config(self) -> dict:
        return {"type": "FrameOffsetLabeler", "pos_offset": self.pos_offset, "neg_offset": self.neg_offset}

    def label(self, new: FrameMeta, stored: StoredMeta) -> np.ndarray:
        n = len(stored)
        out = np.full(n, UNKNOWN, dtype=np.int8)
        if new.index is None or n == 0:
            return out
        d = np.abs(stored.index - np.int64(new.index))
        out[stored.has_index & (d <= self.pos_offset)] = POSITIVE
        out[stored.has_index & (d >= self.neg_offset)] = NEGATIVE
        return out
