"""model.gem: GeM pooling against hand computation, finite gradients at zero, bad input."""

from __future__ import annotations

import pytest
import torch

from airloop_core.model import GeM, gem


def test_gem_matches_hand_computation():
    # channel 0: 1, 2, 3, 4 -> mean of cubes (1 + 8 + 27 + 64) / 4 = 25 -> 25^(1/3)
    # channel 1: 0, -1, 2, 2 -> the two non-positive values clamp to eps:
    #            (2 eps^3 + 8 + 8) / 4 = 4 (+ negligible) -> 4^(1/3)
    x = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]], [[0.0, -1.0], [2.0, 2.0]]]], dtype=torch.float64)
    out = gem(x, p=3.0, eps=1e-6)
    assert out.shape == (1, 2)
    assert out[0, 0].item() == pytest.approx(25.0 ** (1 / 3), rel=1e-12)
    assert out[0, 1].item() == pytest.approx(4.0 ** (1 / 3), rel=1e-9)
    assert GeM()(x.float())[0, 0].item() == pytest.approx(2.9240177, rel=1e-6)
    # p = 1 is the plain mean of the (clamped) values
    assert gem(x, p=1.0)[0, 0].item() == pytest.approx(2.5)


def test_gem_gradient_finite_at_zero_features():
    x = torch.zeros(1, 4, 3, 3, requires_grad=True)
    gem(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_gem_rejects_bad_input():
    with pytest.raises(ValueError, match="B, C, H, W"):
        gem(torch.rand(2, 3))
    with pytest.raises(ValueError, match="p must be"):
        GeM(p=0)
