"""The cheaper training step computes what the step computed before it.

``reference_step`` is ``LifelongLearner.step`` as it was before the cheaper step:
every term through ``penalty()`` (the quadratic penalties as an autograd node, the
teachers on the whole batch every step), the importances through ``importance()``
and ``_accumulate()``, the graph kept on every step. From the same state (a copy
made through ``state_dict``/``load_state_dict`` before each step) the learner's step
must give the same loss terms, parameters and regularizer states, step after step,
across environments, evictions from a full memory and a memory loaded in the middle
of an environment. Teacher memo: used (and checked against the whole-batch teacher)
where it is exact; the tests also break it on purpose and check that the comparison
notices.
"""

from __future__ import annotations

import collections
import contextlib
import copy

import numpy as np
import pytest
import torch

from airloop_core.learner import LifelongLearner
from airloop_core.losses import EWC, StepBatch, triplet_loss
from airloop_core.losses.base import capture_raw
from airloop_core.losses.distill import Distillation
from airloop_core.losses.quadratic import SampledImportancePenalty
from airloop_core.memory import FrameMeta, FrameOffsetLabeler
from airloop_core.methods import METHODS

TINY = {"backbone": "tiny", "dim": 32, "input_size": (32, 40)}
CONFIGS = {
    # Teacher maps rows on their own (BatchNorm frozen) and smooth distances: the memo is used.
    "features/bn-frozen/reference": dict(model_cfg=dict(TINY, freeze_stages=1), store="features",
                                         bn_mode="frozen", variant="reference"),
    # Rows on their own, but RKD's Frobenius norm: the memo for KD only.
    "features/bn-frozen/paper": dict(model_cfg=dict(TINY, freeze_stages=1), store="features", bn_mode="frozen"),
    # Batch statistics couple the rows: no memo, the other changes only.
    "features/bn-train/paper": dict(model_cfg=dict(TINY, freeze_stages=1), store="features", bn_mode="train"),
    "frames/bn-frozen/paper/momentum": dict(model_cfg=dict(TINY, freeze_stages=0), store="frames",
                                            bn_mode="frozen", momentum=0.5),
}
MEMO_CONFIG = "features/bn-frozen/reference"
PER_ITEM = ("features/bn-frozen/reference", "features/bn-frozen/paper")   # fixed inputs, rows on their own


def _learner(method, config):
    kw = dict(CONFIGS[config])
    return LifelongLearner(dict(kw.pop("model_cfg")), method=method, labeler=FrameOffsetLabeler(3, 20),
                           min_frames=8, memory_capacity=16, lr=0.01, seed=0, **kw)


def _frames(seed, n_places=3, per_place=8):
    """Frames of distinct places (colour + stripes + noise); (frame, index) with index = 100 * place + k."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:40, 0:48]
    out = []
    for p in range(n_places):
        colour = rng.uniform(40, 215, size=3)
        freq, angle = rng.uniform(0.2, 0.8), rng.uniform(0, np.pi)
        pattern = 40 * np.sin(freq * (xx * np.cos(angle) + yy * np.sin(angle)))
        for k in range(per_place):
            img = colour[None, None, :] + pattern[..., None] + rng.normal(0, 12, size=(40, 48, 3))
            out.append((np.clip(img, 0, 255).astype(np.uint8), 100 * p + k))
    order = rng.permutation(len(out))
    return [out[i] for i in order]


def scenario(lrn, step):
    """Three environments of 24 frames into a memory of 16 (slots overwritten while training); the
    third re-pushes the first one's frames (same items, another teacher) and, half-way, loads the
    memory the second one ended with. ``step(lrn)`` runs each step; returns what the steps returned."""
    outs, saved = [], None
    for env, seed in (("a", 1), ("b", 2), ("c", 1)):
        lrn.begin_environment(env)
        for i, (frame, index) in enumerate(_frames(seed)):
            lrn.push(frame, FrameMeta(id=i, stamp=float(i), env=env, index=index))
            if i >= 8 and i % 2 == 0:
                outs.append(step(lrn))
            if env == "c" and i == 15:
                lrn.memory.load_state_dict(saved)
        for _ in range(4):
            outs.append(step(lrn))
        saved = lrn.memory.state_dict()
    return outs


def reference_step(lrn):
    """``LifelongLearner.step`` before the cheaper step (see the module docstring)."""
    if not lrn.env_active or len(lrn.memory) < lrn.min_frames:
        return None
    trip = lrn.sampler.sample(lrn.memory, lrn.triplets_per_step)
    if trip is None:
        return None
    items = lrn.memory.items(np.concatenate(trip))
    n, model, regs = lrn.triplets_per_step, lrn.model, lrn.regularizers
    x = lrn._items_to_input(items)
    model.train()
    feats = x if lrn.store == "features" else model.trunk(x)
    with contextlib.ExitStack() as stack:
        cap = stack.enter_context(capture_raw(model)) if lrn._needs_raw else {}
        d = model.head(feats)
    trip_loss = triplet_loss(d[:n], d[n:2 * n], d[2 * n:], lrn.margin)
    batch = StepBatch(inputs=feats, descriptors=d, n_triplets=n, is_features=True,
                      triplet=trip_loss, raw=cap.get("raw"))
    terms = {r.name: r.penalty(model, batch) for r in regs}
    total = trip_loss
    for v in terms.values():
        total = total + v
    lrn.optimizer.zero_grad(set_to_none=True)
    total.backward(retain_graph=any(r.needs_graph for r in regs))
    for r in regs:
        if isinstance(r, SampledImportancePenalty):
            r._calls += 1
            if (r._calls - 1) % r.every == 0:
                r._accumulate(r.importance(model, batch))
        elif isinstance(r, EWC):
            r._accumulate(r.importance(model, batch))
        else:
            r.before_step(model, batch)
    lrn.optimizer.step()
    for r in regs:
        r.after_step(model, batch)
    lrn.version += 1
    out = {"triplet": float(trip_loss.detach())}
    out.update({k: float(v.detach()) for k, v in terms.items()})
    out["total"] = float(total.detach())
    return out


def _close(a: float, b: float, scale: float) -> bool:
    # Relative to the term, and to the step's loss: a term near zero (a student next to its teacher)
    # is a difference of nearly equal numbers, whose relative rounding error is large.
    return abs(a - b) <= 1e-5 * max(abs(a), abs(b)) + 1e-7 * scale


def _assert_same_outputs(got, want, where):
    assert (got is None) == (want is None), where
    if got is not None:
        assert got.keys() == want.keys(), where
        assert all(np.isfinite(v) for v in want.values()), f"{where}: {want}"
        for k in got:
            assert _close(got[k], want[k], max(1.0, abs(want["total"]))), f"{where}: {k} {got[k]!r} != {want[k]!r}"


def _assert_same_tensors(a, b, where):
    if isinstance(a, torch.Tensor):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7, msg=lambda m: f"{where}: {m}")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same_tensors(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_tensors(x, y, f"{where}[{i}]")
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def _assert_same_state(lrn, ref, where):
    for (k, v), (k2, v2) in zip(lrn.model.state_dict().items(), ref.model.state_dict().items()):
        assert k == k2
        _assert_same_tensors(v, v2, f"{where}: {k}")
    for r, r2 in zip(lrn.regularizers, ref.regularizers):
        _assert_same_tensors(r.state_dict(), r2.state_dict(), f"{where}: {r.name}")
    _assert_same_tensors(lrn.optimizer.state_dict()["state"], ref.optimizer.state_dict()["state"],
                         f"{where}: optimizer")


def _stepwise(method, config):
    """Run the scenario with the learner's step, checking each step against ``reference_step``
    on a copy of the state just before it; returns the learner and the number of steps checked."""
    ref = _learner(method, config)
    checked = []

    def step(lrn):
        # A copy: the optimiser's load keeps the given momentum buffers, which the step updates in place.
        ref.load_state_dict(copy.deepcopy(lrn.state_dict(include_memory=True)))
        want = reference_step(ref)
        got = lrn.step()
        where = f"{method} {config} env {lrn.env_name} step {len(checked)}"
        _assert_same_outputs(got, want, where)
        _assert_same_state(lrn, ref, where)
        checked.append(got is not None)
        return got

    lrn = _learner(method, config)
    scenario(lrn, step)
    return lrn, sum(checked)


@pytest.mark.parametrize("config", list(CONFIGS))
@pytest.mark.parametrize("method", sorted(METHODS))
def test_each_step_equals_the_reference_step(method, config):
    lrn, n = _stepwise(method, config)
    assert n >= 30
    for r in lrn.regularizers:
        if isinstance(r, Distillation):
            # The memo serves rows exactly where it is exact, and only there.
            assert (r.memo_hits > 0) == (config in PER_ITEM and r.memo_exact()), (r.memo_hits, r.memo_misses)


def _deviation(a, b) -> float:
    return max((x.double() - y.double()).abs().max().item()
               for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values()) if x.is_floating_point())


@pytest.mark.parametrize("method", ["finetune", "rmas", "rkd", "airloop", "kd"])
def test_trajectory_equals_the_reference_trajectory(method):
    """No resynchronisation: the runs share only their start, and rounding differences grow along
    SGD. The yardstick is the reference itself started one ulp away: the learner's run must stay
    far closer to the reference than that."""
    lrn, ref, nudged = (_learner(method, MEMO_CONFIG) for _ in range(3))
    with torch.no_grad():
        for p in nudged.model.parameters():
            p.copy_(torch.nextafter(p, torch.full_like(p, float("inf"))))
    got = scenario(lrn, LifelongLearner.step)
    want = scenario(ref, reference_step)
    scenario(nudged, reference_step)
    assert sum(g is not None for g in got) >= 30
    for i, (g, w) in enumerate(zip(got, want)):
        assert (g is None) == (w is None)
        if g is not None:
            for k in g:
                assert abs(g[k] - w[k]) <= 1e-4 * max(abs(w[k]), abs(w["total"]), 1.0), (i, k, g[k], w[k])
    assert _deviation(lrn, ref) <= 0.01 * _deviation(nudged, ref)


# ------------------------------------------------------------------ a wrong memo is noticed
def test_a_memo_kept_across_teachers_is_noticed(monkeypatch):
    """One memo for every teacher (not emptied when the environment's teacher changes): env c
    re-pushes env a's items, whose memoised outputs are the previous teacher's."""
    shared: dict = {}

    def entry(self, teacher, mode):
        return shared.setdefault(mode, [teacher, [], [], 0, collections.OrderedDict()])

    monkeypatch.setattr(Distillation, "_memo_entry", entry)
    with pytest.raises(AssertionError, match=r"env c step \d+: rkd -?\d"):   # the rkd term differs
        _stepwise("rkd", MEMO_CONFIG)


def test_a_memo_keyed_by_slot_is_noticed(monkeypatch):
    """Keys naming the memory slot instead of the item: evicted items' outputs serve their successors."""
    real_items = LifelongLearner._item_keys
    last_slots = {}

    def keys(self, items):
        out = real_items(self, items)
        return None if out is None else tuple(int(s) for s in last_slots["slots"])

    def wrap(lrn):
        items = lrn.memory.items

        def recording(slots):
            last_slots["slots"] = np.asarray(slots).reshape(-1)
            return items(slots)
        lrn.memory.items = recording
        return lrn

    monkeypatch.setattr(LifelongLearner, "_item_keys", keys)
    real_init = LifelongLearner.__init__

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        wrap(self)

    monkeypatch.setattr(LifelongLearner, "__init__", init)
    with pytest.raises(AssertionError, match=r"step \d+: rkd -?\d"):          # the rkd term differs
        _stepwise("rkd", MEMO_CONFIG)


def test_a_memo_with_the_frobenius_norm_would_change_the_step(monkeypatch):
    """Why RKD's Frobenius form has no memo: at the start of an environment student and teacher
    agree bit for bit and the norm's gradient is zero; a target off by rounding gives it a unit one."""
    from airloop_core.losses import RKD

    monkeypatch.setattr(RKD, "memo_exact", lambda self: True)
    with pytest.raises(AssertionError, match="env [bc] step"):
        _stepwise("rkd", "features/bn-frozen/paper")


# ------------------------------------------------------------------ memo properties
def test_memo_resume_is_bit_exact(tmp_path):
    """A resumed run starts with an empty memo and repeats the original bit for bit: each item's
    output is computed alone, whatever step first needs it."""
    lrn = _learner("airloop", MEMO_CONFIG)
    outs = []
    scenario(lrn, lambda s: outs.append(s.step()))
    lrn.save(tmp_path / "ck.pt", include_memory=True)
    rkd = lrn.regularizers[1]
    assert rkd.memo_hits > 0
    want = [lrn.step() for _ in range(6)]
    back = LifelongLearner.load(tmp_path / "ck.pt")
    got = [back.step() for _ in range(6)]
    assert all(w is not None for w in want) and got == want
    for v, v2 in zip(lrn.model.state_dict().values(), back.model.state_dict().values()):
        assert torch.equal(v, v2)
    assert back.regularizers[1].memo_hits > 0


def test_memo_is_not_saved_and_the_state_keeps_its_keys():
    lrn = _learner("ifgir", MEMO_CONFIG)
    scenario(lrn, LifelongLearner.step)
    reg = lrn.regularizers[0]
    assert reg.memo_hits > 0 and len(reg.teachers) == 2
    assert set(reg.state_dict()) == {"weight", "teachers"}
    assert len(reg._memo) <= len(reg.teachers)    # old teachers' entries go with them


def test_memo_empties_when_the_teacher_changes_in_place():
    lrn = _learner("rkd", MEMO_CONFIG)
    scenario(lrn, LifelongLearner.step)
    rkd = lrn.regularizers[0]
    t = rkd.teachers[0]
    entry = rkd._memo_entry(t, True)
    assert len(entry[4]) > 0
    with torch.no_grad():
        next(t.parameters()).mul_(1.0)             # any in-place change
    assert len(rkd._memo_entry(t, True)[4]) == 0


def test_memo_bounded_by_memory_capacity():
    lrn = _learner("kd", MEMO_CONFIG)
    kd = lrn.regularizers[0]
    assert kd.memo_items == lrn.memory_capacity == 16
    scenario(lrn, LifelongLearner.step)
    assert kd.memo_misses > 16
    assert all(len(e[4]) <= 16 for e in kd._memo.values())


@pytest.mark.parametrize("power", [1, 2])
def test_quadratic_step_penalty_and_add_grad_equal_penalty(monkeypatch, power):
    """The step's form of the quadratic penalty (buffers, slices of CHUNK elements, gradient added
    after backward) against ``penalty``'s autograd node, with a parameter that is not contiguous,
    slices smaller than a parameter, and Omega changed in place between two steps."""
    from torch import nn

    from airloop_core.losses import RMAS, quadratic

    monkeypatch.setattr(quadratic, "CHUNK", 5)
    torch.manual_seed(0)
    m = nn.Linear(7, 3).double()
    m.weight = nn.Parameter(torch.randn(7, 3, dtype=torch.float64).t())    # (3, 7), not contiguous
    assert not m.weight.is_contiguous()
    x = torch.randn(6, 7, dtype=torch.float64)
    r = RMAS(weight=3.0, power=power)
    r.consolidate(m)
    r.omega = {n: torch.rand_like(p) for n, p in m.named_parameters()}
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    named = list(m.named_parameters())              # one list, as the learner hands it: buffers kept
    for _ in range(3):
        b = StepBatch(inputs=x, descriptors=torch.nn.functional.normalize(m(x), dim=1), n_triplets=2,
                      params=named)
        loss = b.descriptors.sum()
        want_v = r.penalty(m, b)
        (loss + want_v).backward(retain_graph=True)
        want_g = [p.grad.clone() for p in m.parameters()]
        m.zero_grad(set_to_none=True)
        got_v = r.step_penalty(m, b)
        assert not got_v.requires_grad
        (loss + got_v).backward()
        r.add_grad(m, b)
        torch.testing.assert_close(got_v, want_v.detach(), rtol=1e-12, atol=0)
        for p, g in zip(m.parameters(), want_g):
            torch.testing.assert_close(p.grad, g, rtol=1e-12, atol=1e-15)
        m.zero_grad(set_to_none=True)
        r.omega["bias"].mul_(2.0)                   # in place: the buffers must follow
        with torch.no_grad():
            m.weight.add_(0.01)                     # as an optimiser step would
