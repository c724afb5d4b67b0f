"""losses.similarity: triplet Gram and cosine matrices against explicit loops."""

from __future__ import annotations

import math

import pytest
import torch

from airloop_core.losses import (
    cosine_matrix,
    triplet_grams,
)


def _inputs(n: int, d_in: int = 5, seed: int = 1) -> torch.Tensor:
    return torch.randn(3 * n, d_in, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _cos(u, v) -> float:
    dot = sum(a * b for a, b in zip(u, v))
    return dot / (math.sqrt(sum(a * a for a in u)) * math.sqrt(sum(b * b for b in v)))


def test_triplet_grams_and_cosine_matrix_match_loops():
    n = 3
    d = _inputs(n, 4, seed=5)
    g = triplet_grams(d, n).numpy()
    c = cosine_matrix(d).numpy()
    dn = d.numpy()
    for j in range(n):
        vs = [dn[j], dn[n + j], dn[2 * n + j]]
        for r in range(3):
            for s in range(3):
                assert g[j, r, s] == pytest.approx(_cos(vs[r], vs[s]), abs=1e-12)
    for r in range(3 * n):
        for s in range(3 * n):
            assert c[r, s] == pytest.approx(_cos(dn[r], dn[s]), abs=1e-12)
    with pytest.raises(ValueError):
        triplet_grams(d, 2)
