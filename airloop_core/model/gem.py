"""Generalised-mean (GeM) pooling with a fixed exponent (Radenovic et al. 2018)."""

from __future__ import annotations

import torch
from torch import nn


def gem(x: torch.Tensor, p: float = 3.0, eps: float = 1e-6) -> torch.Tensor:
    """GeM over all spatial positions of a feature map.

    For x of shape (B, C, H, W) and Omega the H*W positions:

        f_c = ( 1/|Omega| * sum_{u in Omega} max(x_cu, eps)^p )^(1/p)

    The clamp keeps the base positive, so the p-th root is defined and its
    gradient finite even where a ReLU left exact zeros.
    Returns (B, C).
    """
    if x.ndim != 4:
        raise ValueError(f"gem expects a (B, C, H, W) feature map, got shape {tuple(x.shape)}")
    return x.clamp(min=eps).pow(p).mean(dim=(-2, -1)).pow(1.0 / p)


class GeM(nn.Module):
    """GeM pooling module; p is a fixed constant (not learned), as in AirLoop."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        if not p > 0:
            raise ValueError(f"GeM exponent p must be > 0, got {p}")
        if not eps > 0:
            raise ValueError(f"GeM clamp eps must be > 0, got {eps}")
        self.p = float(p)
        self.eps = float(eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return gem(x, self.p, self.eps)

    def extra_repr(self) -> str:
        return f"p={self.p}, eps={self.eps}"
