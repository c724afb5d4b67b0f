"""Labeler interface shared by the memory's ground-truth labelers.

A labeler turns (new frame, n stored frames) into n relation codes in ONE
vectorised call: ``label(new: FrameMeta, stored: StoredMeta) -> int8 (n,)``
with values POSITIVE / NEGATIVE / UNKNOWN. It must be symmetric in the pair
(``label(a, [b]) == label(b, [a])``) because the memory mirrors each row into
its column. Labelers that need depth set ``needs_depth = True`` and reduce each
depth map once at push time with ``prepare_depth`` (to ``depth_shape``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..frame_meta import FrameMeta, StoredMeta

__all__ = ["Labeler", "stack_metas"]


class Labeler:
    """Base class; subclasses implement ``label``."""

    needs_depth: bool = False
    depth_shape: tuple[int, int] | None = None

    def prepare_depth(self, depth) -> np.ndarray | None:
        """Reduce a depth map for storage (only called when ``needs_depth``)."""
        return None

    def label(self, new: FrameMeta, stored: StoredMeta) -> np.ndarray:
        raise NotImplementedError

    def config(self) -> dict:
        """Plain-dict description (stored in memory checkpoints)."""
        return {"type": type(self).__name__}


def stack_metas(metas: Sequence[FrameMeta], labeler: Labeler | None = None) -> StoredMeta:
    """Stack FrameMetas into a StoredMeta (depths reduced with ``labeler.prepare_depth``)."""
    n = len(metas)
    pose = np.full((n, 7), np.nan)
    index = np.zeros(n, dtype=np.int64)
    has_index = np.zeros(n, dtype=bool)
    for k, m in enumerate(metas):
        if m.pose is not None:
            pose[k] = np.asarray(m.pose, dtype=np.float64)
        if m.index is not None:
            index[k] = int(m.index)
            has_index[k] = True
    depth = None
    if labeler is not None and labeler.needs_depth:
        h, w = labeler.depth_shape
        depth = np.full((n, h, w), np.nan, dtype=np.float32)
        for k, m in enumerate(metas):
            if m.depth is not None:
                depth[k] = labeler.prepare_depth(m.depth)
    return StoredMeta(
        id=np.array([m.id for m in metas], dtype=np.uint64),
        stamp=np.array([m.stamp for m in metas], dtype=np.float64),
        pose=pose,
        index=index,
        has_index=has_index,
        depth=depth,
    )
