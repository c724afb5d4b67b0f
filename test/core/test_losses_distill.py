"""KD, RKD and IFGIR* against hand / numpy computations; teachers are frozen copies."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from airloop_core.losses import IFGIR, KD, RKD, StepBatch
from airloop_core.losses.base import capture_raw


class Toy(nn.Module):
    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.trunk_lin = nn.Linear(4, 4)
        self.mlp = nn.Linear(4, 3)       # like DescriptorNet: head = normalize(mlp(.))
        self.trunk_lin.requires_grad_(False)
        self.double()

    @property
    def lin(self):
        return self.mlp

    def trunk(self, x):
        return self.trunk_lin(x)

    def head(self, f):
        return F.normalize(self.mlp(f), dim=1)

    def forward(self, x):
        return self.head(self.trunk(x))


def _x(n, seed=1):
    return torch.randn(3 * n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _cosmat(v: np.ndarray) -> np.ndarray:
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    return u @ u.T


def _smooth_l1(d: np.ndarray, beta=1.0) -> float:
    a = np.abs(d)
    return float(np.mean(np.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)))


def _perturb(m, scale, seed=7):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.lin.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))


def test_no_teacher_means_zero_penalty():
    m = Toy()
    x = _x(2)
    for cls in (KD, RKD, IFGIR):
        r = cls()
        pen = r.penalty(m, StepBatch(x, m(x), 2))
        assert pen.item() == 0.0 and not pen.requires_grad


def _raw_batch(m, x, n):
    with capture_raw(m) as cap:
        d = m(x)
    return StepBatch(x, d, n, raw=cap["raw"])


def test_kd_smooth_l1_on_raw_descriptors():
    m, n = Toy(), 2
    x = _x(n)
    kd = KD()
    assert (kd.weight, kd.space, kd.needs_raw) == (100.0, "raw", True)
    kd.consolidate(m)
    teacher_raw = m.mlp(m.trunk(x)).detach().numpy()
    _perturb(m, 2.0)        # big change: both branches of smooth-L1 are hit
    b = _raw_batch(m, x, n)
    diff = b.raw.detach().numpy() - teacher_raw
    assert (np.abs(diff) > 1).any() and (np.abs(diff) < 1).any()
    pen = kd.penalty(m, b)
    assert pen.item() == pytest.approx(100.0 * _smooth_l1(diff), rel=1e-12)
    pen.backward()
    assert m.lin.weight.grad is not None and m.lin.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="raw"):
        kd.penalty(m, StepBatch(x, m(x), n))


def test_kd_on_normalized_descriptors():
    m, n = Toy(), 2
    x = _x(n)
    kd = KD(space="normalized", weight=5.0)
    assert not kd.needs_raw
    kd.consolidate(m)
    t = m(x).detach().numpy()
    _perturb(m, 0.5)
    d = m(x)
    expect = 5.0 * _smooth_l1(d.detach().numpy() - t)
    assert kd.penalty(m, StepBatch(x, d, n)).item() == pytest.approx(expect, rel=1e-12)
    with pytest.raises(ValueError):
        KD(space="logits")


def test_rkd_paper_form_frobenius_of_triplet_gram_difference():
    m, n = Toy(), 3
    x = _x(n)
    rkd = RKD()
    assert (rkd.weight, rkd.gram, rkd.distance_kind) == (2.0, "triplet", "frobenius")
    rkd.consolidate(m)
    # Same weights: zero loss, and the gradient (Frobenius norm at 0) is finite.
    d0 = m(x)
    p0 = rkd.penalty(m, StepBatch(x, d0, n))
    assert p0.item() == pytest.approx(0.0, abs=1e-12)
    p0.backward()
    assert torch.isfinite(m.lin.weight.grad).all()
    t = m(x).detach().numpy()
    _perturb(m, 0.5)
    s = m(x).detach().numpy()
    expect = np.mean([np.linalg.norm(_cosmat(s[[j, n + j, 2 * n + j]]) - _cosmat(t[[j, n + j, 2 * n + j]]))
                      for j in range(n)])
    assert rkd.penalty(m, StepBatch(x, m(x), n)).item() == pytest.approx(2.0 * expect, rel=1e-10)


def test_rkd_reference_form_smooth_l1_of_batch_cosine_matrix():
    m, n = Toy(), 2
    x = _x(n)
    rkd = RKD(gram="batch", distance="smooth_l1", weight=3.0)
    rkd.consolidate(m)
    t = m(x).detach().numpy()
    _perturb(m, 0.7)
    s = m(x).detach().numpy()
    expect = _smooth_l1(_cosmat(s) - _cosmat(t))
    assert rkd.penalty(m, StepBatch(x, m(x), n)).item() == pytest.approx(3.0 * expect, rel=1e-10)


def test_rkd_uses_head_on_cached_features():
    m, n = Toy(), 2
    x = _x(n)
    rkd = RKD()
    rkd.consolidate(m)
    t = m(x).detach().numpy()
    _perturb(m, 0.5)
    f = m.trunk(x)
    s = m.head(f)
    via_features = rkd.penalty(m, StepBatch(f, s, n, is_features=True)).item()
    via_images = rkd.penalty(m, StepBatch(x, m(x), n)).item()
    assert via_features == pytest.approx(via_images, rel=1e-12)
    sn = s.detach().numpy()
    expect = np.mean([np.linalg.norm(_cosmat(sn[[j, n + j, 2 * n + j]]) - _cosmat(t[[j, n + j, 2 * n + j]]))
                      for j in range(n)])
    assert via_features == pytest.approx(2.0 * expect, rel=1e-10)


def test_teacher_is_a_frozen_copy_and_rkd_keeps_only_the_last():
    m = Toy()
    rkd, ifgir = RKD(), IFGIR()
    rkd.consolidate(m)
    ifgir.consolidate(m)
    w0 = m.lin.weight.detach().clone()
    _perturb(m, 1.0)
    t = rkd.teachers[0]
    assert torch.equal(t.lin.weight, w0) and not t.training
    assert all(not p.requires_grad for p in t.parameters())
    rkd.consolidate(m)
    ifgir.consolidate(m)
    assert len(rkd.teachers) == 1 and torch.equal(rkd.teachers[0].lin.weight, m.lin.weight)
    assert len(ifgir.teachers) == 2
    assert torch.equal(ifgir.teachers[0].lin.weight, w0)


def test_ifgir_averages_rkd_over_all_teachers():
    m, n = Toy(), 2
    x = _x(n)
    ifgir = IFGIR()
    outs = []
    for k in range(3):          # three previous environments
        ifgir.consolidate(m)
        outs.append(m(x).detach().numpy())
        _perturb(m, 0.4, seed=20 + k)
    s = m(x).detach().numpy()

    def rkd_np(t):
        return np.mean([np.linalg.norm(_cosmat(s[[j, n + j, 2 * n + j]]) - _cosmat(t[[j, n + j, 2 * n + j]]))
                        for j in range(n)])

    expect = 2.0 * np.mean([rkd_np(t) for t in outs])
    assert ifgir.penalty(m, StepBatch(x, m(x), n)).item() == pytest.approx(expect, rel=1e-10)
    # different from RKD against the latest teacher only
    assert expect != pytest.approx(2.0 * rkd_np(outs[-1]), rel=1e-3)


def test_distill_state_round_trip_rebuilds_teachers():
    m, n = Toy(), 2
    x = _x(n)
    ifgir = IFGIR()
    ifgir.consolidate(m)
    _perturb(m, 0.3)
    ifgir.consolidate(m)
    _perturb(m, 0.3, seed=9)
    b = StepBatch(x, m(x), n)
    want = ifgir.penalty(m, b).item()
    restored = IFGIR()
    restored.load_state_dict(ifgir.state_dict())
    # teachers are rebuilt from the student's architecture on first use
    assert restored.penalty(m, b).item() == want
    assert len(restored.teachers) == 2
    with pytest.raises(KeyError):
        RKD().load_state_dict({"weight": 2.0})


@pytest.mark.parametrize("kw", [{"gram": "x"}, {"distance": "l2"}, {"beta": 0}, {"weight": -2}])
def test_rkd_rejects_bad_options(kw):
    with pytest.raises(ValueError):
        RKD(**kw)
