"""SI path integral on a toy quadratic, checked against the closed form."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from airloop_core.losses import SI, StepBatch


class Quad(nn.Module):
    def __init__(self, theta0):
        super().__init__()
        self.theta = nn.Parameter(torch.tensor(theta0, dtype=torch.float64))
        self.fixed = nn.Parameter(torch.ones(2, dtype=torch.float64), requires_grad=False)


C = np.array([1.0, 4.0, 0.5])     # L = 0.5 sum c_i theta_i^2
ETA = 0.1
DUMMY = StepBatch(torch.zeros(3, 1), torch.zeros(3, 2), 1)


def _run(si, m, steps, sign=1.0):
    c = torch.tensor(C, dtype=torch.float64)
    for _ in range(steps):
        m.zero_grad()
        (0.5 * (c * m.theta ** 2).sum()).backward()
        si.before_step(m, DUMMY)
        with torch.no_grad():
            m.theta -= sign * ETA * m.theta.grad      # sign -1: gradient *ascent*
        si.after_step(m, DUMMY)


def test_si_path_integral_matches_closed_form():
    theta0 = np.array([1.0, -2.0, 3.0])
    m = Quad(theta0.tolist())
    si = SI()
    assert (si.weight, si.xi) == (0.1, 0.1)
    si.begin_environment(m)
    steps = 5
    _run(si, m, steps)
    # GD on a quadratic: theta_t = (1 - eta c)^t theta0, g_t = c theta_t,
    # delta_t = -eta g_t  ->  w = sum_t eta (c theta_t)^2
    th = np.array([(1 - ETA * C) ** t * theta0 for t in range(steps)])
    w = (ETA * (C * th) ** 2).sum(axis=0)
    assert si._w["theta"].numpy() == pytest.approx(w, rel=1e-12)
    assert "fixed" not in si._w
    end = (1 - ETA * C) ** steps * theta0
    omega = w / ((end - theta0) ** 2 + 0.1)
    assert si.env_importance(m)["theta"].numpy() == pytest.approx(omega, rel=1e-12)
    # The path integral bounds the loss decrease from above (exact up to the step's curvature).
    dl = 0.5 * (C * theta0 ** 2).sum() - 0.5 * (C * end ** 2).sum()
    assert w.sum() >= dl > 0.5 * w.sum()
    si.consolidate(m)
    assert si.omega["theta"].numpy() == pytest.approx(omega, rel=1e-12)
    assert si.anchors["theta"].numpy() == pytest.approx(end)
    si.begin_environment(m)
    with torch.no_grad():
        m.theta += torch.tensor([0.5, 0.0, -1.0], dtype=torch.float64)
    want = 0.1 * (omega * np.array([0.25, 0.0, 1.0])).sum()
    assert si.penalty(m, DUMMY).item() == pytest.approx(want, rel=1e-12)


def test_si_negative_path_integral_is_clamped_unless_asked():
    for clamp in (True, False):
        m = Quad([1.0, 1.0, 1.0])
        si = SI(clamp=clamp)
        si.begin_environment(m)
        _run(si, m, 3, sign=-1.0)     # moving uphill -> w < 0
        assert (si._w["theta"] < 0).all()
        om = si.env_importance(m)["theta"]
        assert bool((om == 0).all()) is clamp
        assert bool((om < 0).all()) is (not clamp)


def test_si_state_round_trip_and_bad_xi():
    m = Quad([1.0, 2.0, 3.0])
    si = SI(xi=0.5)
    si.begin_environment(m)
    _run(si, m, 2)
    r = SI()
    r.load_state_dict(si.state_dict())
    assert r.xi == 0.5 and torch.equal(r._w["theta"], si._w["theta"]) and r._count == 2
    assert torch.equal(r.env_importance(m)["theta"], si.env_importance(m)["theta"])
    with pytest.raises(ValueError):
        SI(xi=0)
    with pytest.raises(RuntimeError):
        SI().after_step(m, DUMMY)
