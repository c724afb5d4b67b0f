"""FrameOffsetLabeler on hand-made frame indices."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.memory import (
    UNKNOWN,
    FrameMeta,
    FrameOffsetLabeler,
    stack_metas,
)


def meta(pose=None, index=None, depth=None, k=0) -> FrameMeta:
    return FrameMeta(id=k, stamp=float(k), pose=pose, index=index, depth=depth)


def test_frame_offset_labeler():
    lab = FrameOffsetLabeler()  # |d| <= 4 positive, >= 5 negative
    stored = stack_metas([meta(index=i) for i in (100, 104, 96, 105, 95, 1000)] + [meta(index=None)])
    np.testing.assert_array_equal(lab.label(meta(index=100), stored), [1, 1, 1, 0, 0, 0, -1])
    assert np.all(lab.label(meta(index=None), stored) == UNKNOWN)
    lab = FrameOffsetLabeler(2, 6)
    stored = stack_metas([meta(index=i) for i in (2, 3, 5, 6)])
    np.testing.assert_array_equal(lab.label(meta(index=0), stored), [1, -1, -1, 0])
    with pytest.raises(ValueError, match="neg_offset=4 must be > pos_offset=4"):
        FrameOffsetLabeler(4, 4)
    with pytest.raises(ValueError, match="integers"):
        FrameOffsetLabeler(1.5, 3)
