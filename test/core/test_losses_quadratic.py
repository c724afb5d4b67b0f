"""losses.quadratic.QuadraticPenalty: hand values, autograd agreement, importance averaging, state round trip.

Expected values come from hand-worked numbers or explicit expressions, never from the code under test.
"""

from __future__ import annotations

import pytest
import torch

from airloop_core.losses import (
    trainable_parameters,
)
from airloop_core.losses.quadratic import QuadraticPenalty


def test_quadratic_penalty_hand_values_and_only_trainable(toy_net):
    m = toy_net(d_in=2, d_out=1)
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


def test_quadratic_penalty_matches_autograd_expression_on_random_values(toy_net):
    m = toy_net(d_in=6, d_out=5, seed=3)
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


def test_quadratic_importance_running_mean_and_env_average(toy_net):
    m = toy_net(d_in=1, d_out=1)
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


def test_quadratic_state_round_trip(toy_net):
    m = toy_net()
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
