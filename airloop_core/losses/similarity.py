"""Similarity (Gram) matrices of a step's descriptors, shared by RMAS and RKD.

Two layouts, both on the cosine similarity ``sim(x, y) = x.y / (|x| |y|)``:

- ``'triplet'`` (paper, eqs. 10 and 11): one 3x3 matrix per triplet,
  ``S_k = [[sim(a,a), sim(a,p), sim(a,n)], [sim(p,a), ...], ...]`` -> (n, 3, 3).
- ``'batch'`` (reference code): one (3n)x(3n) matrix over all the step's
  descriptors, diagonal included -> (1, 3n, 3n).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

GRAMS = ("triplet", "batch")


def check_gram(gram: str) -> str:
    if gram not in GRAMS:
        raise ValueError(f"gram must be one of {GRAMS}, got {gram!r}")
    return gram


def cosine_matrix(x: torch.Tensor) -> torch.Tensor:
    """(B, D) -> (B, B) cosine similarities."""
    if x.ndim != 2:
        raise ValueError(f"descriptors must be (B, D), got shape {tuple(x.shape)}")
    u = F.normalize(x, dim=1)
    return u @ u.T


def triplet_grams(descriptors: torch.Tensor, n_triplets: int) -> torch.Tensor:
    """(3n, D) laid out [a..., p..., n...] -> (n, 3, 3) per-triplet cosine Gram matrices."""
    if descriptors.ndim != 2 or descriptors.shape[0] != 3 * n_triplets:
        raise ValueError(f"descriptors must be (3*{n_triplets}, D), got {tuple(descriptors.shape)}")
    t = descriptors.reshape(3, n_triplets, -1).transpose(0, 1)   # (n, 3, D): a, p, n rows
    u = F.normalize(t, dim=2)
    return u @ u.transpose(1, 2)


def grams(descriptors: torch.Tensor, n_triplets: int, gram: str) -> torch.Tensor:
    """Gram matrices of the chosen layout, always batched: (n, 3, 3) or (1, 3n, 3n)."""
    if check_gram(gram) == "triplet":
        return triplet_grams(descriptors, n_triplets)
    return cosine_matrix(descriptors).unsqueeze(0)
