"""losses.MAS: importance is the squared gradient of the mean raw descriptor norm."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from airloop_core.losses import (
    MAS,
    StepBatch,
)


def test_mas_importance_squared_gradient_of_mean_raw_norm(toy_net):
    n = 2
    m, x = toy_net(), toy_net.inputs(n)
    raw = m(x)
    b = StepBatch(inputs=x, descriptors=raw / raw.norm(dim=1, keepdim=True), n_triplets=n, raw=raw)
    mas = MAS()
    mas.before_step(m, b)
    imp = mas.env_importance(m)

    def mean_norm():
        d = m(x).numpy()
        return np.mean([math.sqrt(sum(v * v for v in row)) for row in d])

    for idx in [(0, 0), (2, 3)]:
        vals = []
        for s in (1, -1):
            with torch.no_grad():
                m.lin.weight[idx] += s * 1e-6
                vals.append(mean_norm())
                m.lin.weight[idx] -= s * 1e-6
        g = (vals[0] - vals[1]) / 2e-6
        assert imp["lin.weight"][idx].item() == pytest.approx(g * g, rel=1e-5)
    with pytest.raises(ValueError, match="raw"):
        MAS().before_step(m, m.batch(x, n))
