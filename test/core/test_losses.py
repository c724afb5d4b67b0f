"""Triplet loss, Gram matrices, quadratic penalty, RMAS / MAS / EWC importances.

Expected values come from hand-worked numbers, explicit Python loops over
vector components, or central finite differences in float64, never from the
code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from airloop_core.losses import (EWC, MAS, RMAS, StepBatch, cosine_matrix, trainable_parameters,
                                 triplet_grams, triplet_loss)
from airloop_core.losses.quadratic import QuadraticPenalty


class Toy(nn.Module):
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


def _inputs(n: int, d_in: int = 5, seed: int = 1) -> torch.Tensor:
    return torch.randn(3 * n, d_in, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _batch(model, x, n):
    d = model(x)
    return StepBatch(inputs=x, descriptors=d, n_triplets=n)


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


# ---------------------------------------------------------------- triplet loss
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


# ---------------------------------------------------------------- Gram matrices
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


# ---------------------------------------------------------------- quadratic penalty
def test_quadratic_penalty_hand_values_and_only_trainable():
    m = Toy(d_in=2, d_out=1)
    with torch.no_grad():
        m.lin.weight.copy_(torch.tensor([[1.0, 2.0]]))
        m.lin.bias.copy_(torch.tensor([3.0]))
    q = QuadraticPenalty(weight=10.0)
    assert q.penalty(m).item() == 0.0                  # nothing consolidated yet
    q._accumulate({"lin.weight": torch.tensor([[1.0, 4.0]], dtype=torch.float64),
                   "lin.bias": torch.tensor([0.5], dtype=torch.float64)})
    q.consolidate(m)                                   # anchors = (1, 2, 3)
    assert set(q.anchors) == {"lin.weight", "lin.bias"}   # frozen trunk excluded
    with torch.no_grad():
        m.lin.weight.copy_(torch.tensor([[2.0, 1.5]]))    # deltas 1, -0.5
        m.lin.bias.copy_(torch.tensor([1.0]))             # delta -2
    # 10 * (1*1 + 4*0.25 + 0.5*4) = 40
    pen = q.penalty(m)
    assert pen.item() == pytest.approx(40.0)
    pen.backward()   # d/dw = 2*lambda*Omega*delta
    assert m.lin.weight.grad.flatten().tolist() == pytest.approx([20.0, -40.0])
    assert m.lin.bias.grad.tolist() == pytest.approx([-20.0])
    m.zero_grad()
    (0.5 * q.penalty(m)).backward()  # upstream gradient != 1 is honoured
    assert m.lin.weight.grad.flatten().tolist() == pytest.approx([10.0, -20.0])


def test_quadratic_penalty_matches_autograd_expression_on_random_values():
    m = Toy(d_in=6, d_out=5, seed=3)
    g = torch.Generator().manual_seed(4)
    q = QuadraticPenalty(weight=7.0)
    q._accumulate({n: torch.rand(p.shape, generator=g, dtype=p.dtype) for n, p in trainable_parameters(m)})
    q.consolidate(m)
    with torch.no_grad():
        for _, p in trainable_parameters(m):
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    pen = q.penalty(m)
    pen.backward()
    got = {n: p.grad.clone() for n, p in trainable_parameters(m)}
    m.zero_grad()
    ref = 7.0 * sum((q.omega[n] * (p - q.anchors[n]) ** 2).sum() for n, p in trainable_parameters(m))
    ref.backward()
    assert pen.item() == pytest.approx(ref.item(), rel=1e-12)
    for n, p in trainable_parameters(m):
        assert torch.allclose(got[n], p.grad, rtol=1e-12, atol=0)


def test_quadratic_importance_running_mean_and_env_average():
    m = Toy(d_in=1, d_out=1)
    q = QuadraticPenalty(weight=1.0)

    def imp(v):
        return {"lin.weight": torch.tensor([[v]], dtype=torch.float64),
                "lin.bias": torch.tensor([2 * v], dtype=torch.float64)}

    for v in (1.0, 2.0, 6.0):         # env 1: mean 3
        q._accumulate(imp(v))
    q.consolidate(m)
    assert q.omega["lin.weight"].item() == pytest.approx(3.0)
    assert q.n_envs == 1
    q._accumulate(imp(5.0))           # env 2: mean 5 -> average over envs (3 + 5) / 2
    q.consolidate(m)
    assert q.omega["lin.weight"].item() == pytest.approx(4.0)
    assert q.omega["lin.bias"].item() == pytest.approx(8.0)
    q.consolidate(m)                  # an environment without steps does not dilute Omega
    assert q.omega["lin.weight"].item() == pytest.approx(4.0) and q.n_envs == 2


def test_quadratic_state_round_trip():
    m = Toy()
    q = QuadraticPenalty(3.0)
    q._accumulate({n: torch.ones_like(p) for n, p in trainable_parameters(m)})
    q.consolidate(m)
    q._accumulate({n: 2 * torch.ones_like(p) for n, p in trainable_parameters(m)})
    r = QuadraticPenalty(1.0)
    r.load_state_dict(q.state_dict())
    assert r.weight == 3.0 and r.n_envs == 1 and r._count == 1
    assert torch.equal(r.omega["lin.weight"], q.omega["lin.weight"])
    assert torch.equal(r._acc["lin.bias"], q._acc["lin.bias"])
    with pytest.raises(KeyError):
        r.load_state_dict({"weight": 1.0})


# ---------------------------------------------------------------- RMAS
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


def test_rmas_importance_is_squared_gradient_of_triplet_gram_norm():
    n = 3
    m, x = Toy(), _inputs(n)
    exact = RMAS(estimator="per_triplet")
    approx = RMAS(estimator="mean")
    b = _batch(m, x, n)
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


def test_rmas_reference_form_batch_matrix_abs_gradient():
    n = 2
    m, x = Toy(), _inputs(n)
    r = RMAS(gram="batch", power=1)
    r.before_step(m, _batch(m, x, n))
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


def test_rmas_running_mean_every_and_penalty_after_consolidate():
    n = 2
    m = Toy()
    xs = [_inputs(n, seed=s) for s in (10, 11, 12)]
    single = []
    for x in xs:
        r1 = RMAS()
        r1.before_step(m, _batch(m, x, n))
        single.append(r1.env_importance(m)["lin.weight"])
    r = RMAS(every=1)
    r2 = RMAS(every=2)                 # uses steps 1 and 3 only
    r4 = RMAS()                        # default every=4: step 1 only
    assert r4.every == 4
    for x in xs:
        b = _batch(m, x, n)
        r.before_step(m, b)
        r2.before_step(m, b)
        r4.before_step(m, b)
    assert torch.allclose(r.env_importance(m)["lin.weight"], sum(single) / 3)
    assert torch.allclose(r2.env_importance(m)["lin.weight"], (single[0] + single[2]) / 2)
    assert torch.allclose(r4.env_importance(m)["lin.weight"], single[0])
    # the schedule restarts with each environment: its first step accumulates
    r4.consolidate(m)
    r4.before_step(m, _batch(m, xs[1], n))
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


# ---------------------------------------------------------------- MAS and EWC
def test_mas_importance_squared_gradient_of_mean_raw_norm():
    n = 2
    m, x = Toy(), _inputs(n)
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
        MAS().before_step(m, _batch(m, x, n))


def test_ewc_importance_is_squared_triplet_gradient():
    n = 2
    m, x = Toy(), _inputs(n, seed=3)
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
