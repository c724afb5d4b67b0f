"""losses.RMAS: importance is the squared gradient of the triplet Gram norm (paper form) or the batch form.

Expected values come from explicit Python loops or central finite differences in float64.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from airloop_core.losses import (
    RMAS,
)


def _cos(u, v) -> float:
    dot = sum(a * b for a, b in zip(u, v))
    return dot / (math.sqrt(sum(a * a for a in u)) * math.sqrt(sum(b * b for b in v)))


def _gram_norms_np(desc: np.ndarray, n: int) -> list[float]:
    """Per-triplet ||S_j||_F with S_j the 3x3 cosine matrix of (a_j, p_j, n_j), by explicit loops."""
    out = []
    for j in range(n):
        vs = [desc[j], desc[n + j], desc[2 * n + j]]
        out.append(math.sqrt(sum(_cos(u, v) ** 2 for u in vs for v in vs)))
    return out


def _fd_gram_grad(model, x, n, param, idx, reducer, h=1e-6):
    """Central difference of reducer(per-triplet Gram norms) w.r.t. one parameter entry."""
    vals = []
    for s in (+1, -1):
        with torch.no_grad():
            param[idx] += s * h
            d = model(x).numpy()
            param[idx] -= s * h
        vals.append(reducer(_gram_norms_np(d, n)))
    return (vals[0] - vals[1]) / (2 * h)


def test_rmas_importance_is_squared_gradient_of_triplet_gram_norm(toy_net):
    n = 3
    m, x = toy_net(), toy_net.inputs(n)
    exact = RMAS(estimator="per_triplet")
    approx = RMAS(estimator="mean")
    b = m.batch(x, n)
    exact.before_step(m, b)
    approx.before_step(m, b)
    ie = exact.env_importance(m)
    ia = approx.env_importance(m)
    assert set(ie) == {"lin.weight", "lin.bias"}
    for idx in [(0, 0), (1, 3), (3, 2)]:
        per = [_fd_gram_grad(m, x, n, m.lin.weight, idx, lambda v, j=j: v[j]) for j in range(n)]
        assert ie["lin.weight"][idx].item() == pytest.approx(np.mean(np.square(per)), rel=1e-5)
        g_mean = _fd_gram_grad(m, x, n, m.lin.weight, idx, np.mean)
        assert ia["lin.weight"][idx].item() == pytest.approx(g_mean ** 2, rel=1e-5)
        # mean of squares >= square of mean: the documented under-estimate
        assert ie["lin.weight"][idx].item() >= ia["lin.weight"][idx].item() - 1e-12
    g_b = _fd_gram_grad(m, x, n, m.lin.bias, (1,), np.mean)
    assert ia["lin.bias"][1].item() == pytest.approx(g_b ** 2, rel=1e-5)


def test_rmas_reference_form_batch_matrix_abs_gradient(toy_net):
    n = 2
    m, x = toy_net(), toy_net.inputs(n)
    r = RMAS(gram="batch", power=1)
    r.before_step(m, m.batch(x, n))
    imp = r.env_importance(m)

    def batch_norm(desc):
        return math.sqrt(sum(_cos(u, v) ** 2 for u in desc for v in desc))

    for idx in [(0, 1), (2, 4)]:
        vals = []
        for s in (1, -1):
            with torch.no_grad():
                m.lin.weight[idx] += s * 1e-6
                vals.append(batch_norm(m(x).numpy()))
                m.lin.weight[idx] -= s * 1e-6
        g = (vals[0] - vals[1]) / 2e-6
        assert imp["lin.weight"][idx].item() == pytest.approx(abs(g), rel=1e-5)


def test_rmas_running_mean_every_and_penalty_after_consolidate(toy_net):
    n = 2
    m = toy_net()
    xs = [toy_net.inputs(n, seed=s) for s in (10, 11, 12)]
    single = []
    for x in xs:
        r1 = RMAS()
        r1.before_step(m, m.batch(x, n))
        single.append(r1.env_importance(m)["lin.weight"])
    r = RMAS(every=1)
    r2 = RMAS(every=2)                 # uses steps 1 and 3 only
    r4 = RMAS()                        # default every=4: step 1 only
    assert r4.every == 4
    for x in xs:
        b = m.batch(x, n)
        r.before_step(m, b)
        r2.before_step(m, b)
        r4.before_step(m, b)
    assert torch.allclose(r.env_importance(m)["lin.weight"], sum(single) / 3)
    assert torch.allclose(r2.env_importance(m)["lin.weight"], (single[0] + single[2]) / 2)
    assert torch.allclose(r4.env_importance(m)["lin.weight"], single[0])
    # the schedule restarts with each environment: its first step accumulates
    r4.consolidate(m)
    r4.before_step(m, m.batch(xs[1], n))
    assert torch.allclose(r4.env_importance(m)["lin.weight"], single[1])
    assert r.penalty(m, None).item() == 0.0        # first environment: nothing to protect
    r.consolidate(m)
    assert r._acc is None and r.omega is not None
    with torch.no_grad():
        m.lin.weight.add_(0.1)
    expect = 100.0 * (r.omega["lin.weight"] * 0.01).sum().item()
    assert r.penalty(m, None).item() == pytest.approx(expect, rel=1e-9)


def test_rmas_rejects_bad_options():
    for kw in ({"gram": "pairs"}, {"power": 3}, {"estimator": "sum"}, {"every": 0}, {"weight": -1},
               {"weight": float("nan")}):
        with pytest.raises(ValueError):
            RMAS(**kw)
