"""Per-frame metadata pushed into the memory together with the frame item."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FrameMeta", "StoredMeta"]


@dataclass(frozen=True, eq=False)  # eq on ndarray fields would be ambiguous
class FrameMeta:
    """Ground truth of one frame.

    ``id``: caller's unique frame id (uint64 range); ``stamp``: seconds;
    ``env``: environment name; ``pose``: ``[x,y,z,qx,qy,qz,qw]`` world <- body
    (world <- optical camera for ``CovisibilityLabeler``) or None when unknown;
    ``index``: position along the route/sequence (frame-offset labels) or None;
    ``depth``: (H, W) z-depth in metres (covisibility labels) or None.
    """

    id: int
    stamp: float
    env: str = ""
    pose: np.ndarray | None = None
    index: int | None = None
    depth: np.ndarray | None = field(default=None, repr=False)


@dataclass(frozen=True, eq=False)
class StoredMeta:
    """Metadata of n stored frames as arrays, the labelers' vectorised input.

    ``pose`` (n, 7) float64, rows of NaN where unknown; ``index`` (n,) int64 with
    ``has_index`` (n,) bool; ``stamp`` (n,) float64; ``id`` (n,) uint64;
    ``depth`` (n, h, w) float32 (already reduced by the labeler's
    ``prepare_depth``, NaN where unknown) or None when the labeler needs none.
    """

    id: np.ndarray
    stamp: np.ndarray
    pose: np.ndarray
    index: np.ndarray
    has_index: np.ndarray
    depth: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.id.shape[0])
