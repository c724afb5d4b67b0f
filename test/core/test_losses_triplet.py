"""losses.triplet_loss: hand values, gradient direction, bad shapes."""

from __future__ import annotations

import math

import pytest
import torch

from airloop_core.losses import (
    triplet_loss,
)


def _cos(u, v) -> float:
    dot = sum(a * b for a, b in zip(u, v))
    return dot / (math.sqrt(sum(a * a for a in u)) * math.sqrt(sum(b * b for b in v)))


def test_triplet_loss_hand_values():
    a = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    p = torch.tensor([[1.0, 1.0], [0.0, 1.0]])    # cos = 1/sqrt2, 1
    n = torch.tensor([[0.0, 1.0], [3.0, 0.0]])    # cos = 0, 0
    # triplet 1: 0 - 0.7071 + 1 = 0.2929; triplet 2: 0 - 1 + 1 = 0 -> mean 0.14645
    assert triplet_loss(a, p, n).item() == pytest.approx((1 - 1 / math.sqrt(2)) / 2, abs=1e-6)
    assert triplet_loss(a, p, n, margin=0.5).item() == pytest.approx(0.0, abs=1e-7)
    # margin 2: 2 - 0.7071 = 1.2929 and 2 - 1 = 1 -> mean 1.14645
    assert triplet_loss(a, p, n, margin=2.0).item() == pytest.approx((2 - 1 / math.sqrt(2) + 1) / 2, abs=1e-6)


def test_triplet_loss_gradient_pulls_positive_pushes_negative():
    a = torch.tensor([[1.0, 0.2]], requires_grad=True)
    p = torch.tensor([[0.5, 1.0]], requires_grad=True)
    n = torch.tensor([[1.0, 0.0]], requires_grad=True)
    triplet_loss(a, p, n).backward()
    # Gradient descent on p must raise cos(a, p); on n must lower cos(a, n).
    with torch.no_grad():
        p2, n2 = p - 0.01 * p.grad, n - 0.01 * n.grad
        assert _cos(a[0].tolist(), p2[0].tolist()) > _cos(a[0].tolist(), p[0].tolist())
        assert _cos(a[0].tolist(), n2[0].tolist()) < _cos(a[0].tolist(), n[0].tolist())


@pytest.mark.parametrize("bad", [
    (torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2, 3)),
    (torch.zeros(3), torch.zeros(3), torch.zeros(3)),
    (torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0, 3)),
])
def test_triplet_loss_rejects_bad_shapes(bad):
    with pytest.raises(ValueError):
        triplet_loss(*bad)
