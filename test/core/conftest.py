"""Fixtures shared by the core tests."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from airloop_core.losses import StepBatch


class ToyNet(nn.Module):
    """f(x) = W x + b after a frozen linear trunk; descriptors are NOT normalised."""

    def __init__(self, d_in: int = 5, d_out: int = 4, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.frozen = nn.Linear(d_in, d_in)
        self.lin = nn.Linear(d_in, d_out)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g))
        self.frozen.requires_grad_(False)
        self.double()

    def trunk(self, x):
        return self.frozen(x)

    def head(self, f):
        return self.lin(f)

    def forward(self, x):
        return self.head(self.trunk(x))

    @staticmethod
    def inputs(n_triplets: int, d_in: int = 5, seed: int = 1) -> torch.Tensor:
        """Random float64 inputs for ``n_triplets`` (anchor, positive, negative) triplets."""
        return torch.randn(3 * n_triplets, d_in, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)

    def batch(self, x, n_triplets: int) -> StepBatch:
        return StepBatch(inputs=x, descriptors=self(x), n_triplets=n_triplets)


@pytest.fixture
def toy_net():
    """The :class:`ToyNet` class (a two-layer linear model in float64) for the regularizer tests."""
    return ToyNet
