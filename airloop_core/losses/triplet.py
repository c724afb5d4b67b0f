"""Triplet loss on cosine similarity (paper eq. 5, ``eqn:triplet-loss``).

    L = mean_i max(0, sim(a_i, n_i) - sim(a_i, p_i) + margin)

The paper leaves the margin ``delta`` unspecified; the default 1.0 is the
reference code's value. With cosine similarity in [-1, 1] a margin of 1 keeps
pushing until sim(a, p) - sim(a, n) >= 1.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

DEFAULT_MARGIN = 1.0


def triplet_loss(anchors: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor,
                 margin: float = DEFAULT_MARGIN) -> torch.Tensor:
    """Mean hinge ``max(0, cos(a, n) - cos(a, p) + margin)`` over the n triplets (each (n, D))."""
    if anchors.ndim != 2:
        raise ValueError(f"anchors must be (n, D), got shape {tuple(anchors.shape)}")
    for name, t in (("positives", positives), ("negatives", negatives)):
        if t.shape != anchors.shape:
            raise ValueError(f"{name} shape {tuple(t.shape)} != anchors shape {tuple(anchors.shape)}")
    if anchors.shape[0] == 0:
        raise ValueError("triplet_loss needs at least one triplet, got 0")
    if not math.isfinite(float(margin)):
        raise ValueError(f"margin must be finite, got {margin!r}")
    s_ap = F.cosine_similarity(anchors, positives, dim=1)
    s_an = F.cosine_similarity(anchors, negatives, dim=1)
    return torch.clamp(s_an - s_ap + float(margin), min=0).mean()
