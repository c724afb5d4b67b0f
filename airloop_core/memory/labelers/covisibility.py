"""Training labels from visual overlap: :class:`CovisibilityLabeler`, sIoU between depth + pose frames.

The overlap measure is :mod:`.surface_iou` (paper eq. 13); the camera conventions, depth
subsampling and TartanAir's intrinsics and poses are :mod:`.depth_camera`. ``bench/bench_memory.py``
measures the cost of a push.
"""

from __future__ import annotations

import numpy as np

from ..frame_meta import FrameMeta, StoredMeta
from ..relations import NEGATIVE, POSITIVE, UNKNOWN
from .base import Labeler
from .depth_camera import TARTANAIR_K, downsample_depth, intrinsics_matrix
from .surface_iou import OCCLUSION_LOOKUPS, SIOU_MODES, siou_batch

__all__ = ["CovisibilityLabeler"]


class CovisibilityLabeler(Labeler):
    """TartanAir-style labels from sIoU between depth + optical-camera poses.

    Fixed thresholds (default, the paper's training labels): positive if
    ``sIoU > pos_siou`` (0.7), negative if ``sIoU < neg_siou`` (0.1), else unknown;
    paper test labels use ``sIoU > 0.5``.

    ``adaptive=True`` follows the reference code's per-anchor thresholds,
    adapted to streaming: when a frame is pushed its sIoU values against the
    stored frames give ``hi = clip(quantile(q_hi), *pos_clamp)`` and
    ``lo = min(quantile(q_lo), hi)`` (defaults 10 % / 90 %, clamp [0.4, 0.7]);
    positive if ``sIoU > hi``, negative if ``sIoU < lo``. Each pair is thus
    labelled once, by the later frame's thresholds (the memory mirrors it).

    ``intrinsics`` describe the depth maps as pushed (``depth_size`` (H, W),
    default TartanAir 480x640, K fx=fy=320, cx=320, cy=240). Depth is stored
    subsampled by ``depth_stride`` (8 -> 60x80 float32, 19 KB per frame).
    """

    needs_depth = True

    def __init__(
        self,
        intrinsics=TARTANAIR_K,
        pos_siou: float = 0.7,
        neg_siou: float = 0.1,
        depth_size: tuple[int, int] = (480, 640),
        depth_stride: int = 8,
        n_probes: int = 1200,
        cells: tuple[int, int] = (16, 12),
        occlusion_tol: float = 0.01,
        mode: str = "symmetric",
        occlusion_lookup: str = "max4",
        adaptive: bool = False,
        adaptive_quantiles: tuple[float, float] = (0.1, 0.9),
        adaptive_pos_clamp: tuple[float, float] = (0.4, 0.7),
    ):
        if not (0.0 <= neg_siou <= pos_siou <= 1.0):
            raise ValueError(f"need 0 <= neg_siou <= pos_siou <= 1, got neg={neg_siou}, pos={pos_siou}")
        if mode not in SIOU_MODES:
            raise ValueError(f"mode must be one of {SIOU_MODES}, got {mode!r}")
        if occlusion_lookup not in OCCLUSION_LOOKUPS:
            raise ValueError(f"occlusion_lookup must be one of {OCCLUSION_LOOKUPS}, got {occlusion_lookup!r}")
        ql, qh = adaptive_quantiles
        if not (0.0 <= ql <= qh <= 1.0):
            raise ValueError(f"adaptive_quantiles must satisfy 0 <= lo <= hi <= 1, got {adaptive_quantiles}")
        cl, ch = adaptive_pos_clamp
        if not (0.0 <= cl <= ch <= 1.0):
            raise ValueError(f"adaptive_pos_clamp must satisfy 0 <= lo <= hi <= 1, got {adaptive_pos_clamp}")
        if len(depth_size) != 2:
            raise ValueError(f"depth_size must be (H, W), got {depth_size}")
        self.depth_size = (int(depth_size[0]), int(depth_size[1]))
        self.intrinsics = intrinsics_matrix(intrinsics)
        probe = np.zeros(self.depth_size, dtype=np.float32)
        _, self.K_small = downsample_depth(probe, self.intrinsics, depth_stride)
        self.depth_stride = int(depth_stride)
        self.depth_shape = (self.depth_size[0] // self.depth_stride, self.depth_size[1] // self.depth_stride)
        self.pos_siou = float(pos_siou)
        self.neg_siou = float(neg_siou)
        self.n_probes = int(n_probes)
        self.cells = (int(cells[0]), int(cells[1]))
        self.occlusion_tol = float(occlusion_tol)
        self.mode = mode
        self.occlusion_lookup = occlusion_lookup
        self.adaptive = bool(adaptive)
        self.adaptive_quantiles = (float(ql), float(qh))
        self.adaptive_pos_clamp = (float(cl), float(ch))

    def config(self) -> dict:
        return {
            "type": "CovisibilityLabeler",
            "intrinsics": self.intrinsics.tolist(),
            "pos_siou": self.pos_siou,
            "neg_siou": self.neg_siou,
            "depth_size": list(self.depth_size),
            "depth_stride": self.depth_stride,
            "n_probes": self.n_probes,
            "cells": list(self.cells),
            "occlusion_tol": self.occlusion_tol,
            "mode": self.mode,
            "occlusion_lookup": self.occlusion_lookup,
            "adaptive": self.adaptive,
            "adaptive_quantiles": list(self.adaptive_quantiles),
            "adaptive_pos_clamp": list(self.adaptive_pos_clamp),
        }

    def prepare_depth(self, depth) -> np.ndarray:
        """Validate a full-size depth map and subsample it to ``depth_shape``."""
        d = np.asarray(depth)
        if d.shape != self.depth_size:
            raise ValueError(f"depth must have shape {self.depth_size}, got {d.shape}")
        if not np.issubdtype(d.dtype, np.floating):
            raise ValueError(f"depth must be a float array in metres, got dtype {d.dtype}")
        return downsample_depth(d, self.intrinsics, self.depth_stride)[0]

    def scores(self, new: FrameMeta, stored: StoredMeta) -> np.ndarray:
        """sIoU (n,) of the new frame (depth already prepared) against stored frames; NaN = unknown."""
        n = len(stored)
        if new.pose is None or new.depth is None or stored.depth is None or n == 0:
            return np.full(n, np.nan)
        return siou_batch(
            new.depth,
            new.pose,
            stored.depth,
            stored.pose,
            self.K_small,
            n_probes=self.n_probes,
            cells=self.cells,
            occlusion_tol=self.occlusion_tol,
            mode=self.mode,
            occlusion_lookup=self.occlusion_lookup,
        )

    def thresholds(self, scores: np.ndarray) -> tuple[float, float]:
        """(neg, pos) thresholds for one anchor's score row (fixed or adaptive)."""
        if not self.adaptive:
            return self.neg_siou, self.pos_siou
        s = scores[np.isfinite(scores)]
        if s.size == 0:
            return self.neg_siou, self.pos_siou
        hi = float(np.clip(np.quantile(s, self.adaptive_quantiles[1]), *self.adaptive_pos_clamp))
        lo = float(min(np.quantile(s, self.adaptive_quantiles[0]), hi))
        return lo, hi

    def label(self, new: FrameMeta, stored: StoredMeta) -> np.ndarray:
        s = self.scores(new, stored)
        lo, hi = self.thresholds(s)
        out = np.full(s.shape[0], UNKNOWN, dtype=np.int8)
        fin = np.isfinite(s)
        out[fin & (s > hi)] = POSITIVE
        out[fin & (s < lo)] = NEGATIVE
        return out
