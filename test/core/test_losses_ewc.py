"""losses.EWC: importance is the squared gradient of the triplet loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from airloop_core.losses import (
    EWC,
    StepBatch,
    triplet_loss,
)


def _cos(u, v) -> float:
    dot = sum(a * b for a, b in zip(u, v))
    return dot / (math.sqrt(sum(a * a for a in u)) * math.sqrt(sum(b * b for b in v)))


def test_ewc_importance_is_squared_triplet_gradient(toy_net):
    n = 2
    m, x = toy_net(), toy_net.inputs(n, seed=3)
    d = m(x)
    t = triplet_loss(d[:n], d[n:2 * n], d[2 * n:], margin=1.5)
    b = StepBatch(inputs=x, descriptors=d, n_triplets=n, triplet=t)
    e = EWC()
    e.before_step(m, b)
    imp = e.env_importance(m)

    def loss_np():
        dd = m(x).numpy()
        return np.mean([max(0.0, _cos(dd[j], dd[2 * n + j]) - _cos(dd[j], dd[n + j]) + 1.5)
                        for j in range(n)])

    for idx in [(1, 1), (3, 0)]:
        vals = []
        for s in (1, -1):
            with torch.no_grad():
                m.lin.weight[idx] += s * 1e-6
                vals.append(loss_np())
                m.lin.weight[idx] -= s * 1e-6
        g = (vals[0] - vals[1]) / 2e-6
        assert imp["lin.weight"][idx].item() == pytest.approx(g * g, rel=1e-5, abs=1e-14)
    assert e.weight == 200.0
