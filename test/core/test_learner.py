"""LifelongLearner end to end on the tiny backbone: training, environments, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from airloop_core.checkpoint import MAGIC, load_checkpoint
from airloop_core.learner import LifelongLearner
from airloop_core.losses import triplet_loss
from airloop_core.memory import FrameMeta, FrameOffsetLabeler
from airloop_core.methods import METHODS, method_terms

SIZE = (32, 40)
TINY = {"backbone": "tiny", "dim": 32, "input_size": SIZE}


def _learner(method="airloop", **kw):
    kw.setdefault("labeler", FrameOffsetLabeler(pos_offset=3, neg_offset=20))
    kw.setdefault("min_frames", 8)
    return LifelongLearner(dict(kw.pop("model_cfg", TINY)), method=method, **kw)


def _place_frames(n_places, per_place, seed, shape=(40, 48)):
    """Frames of distinct 'places' (colour + stripe pattern) with per-frame noise.

    index = 100 * place + k, so with FrameOffsetLabeler(3, 20) frames of the
    same place are positives and frames of different places negatives.
    """
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    frames, metas = [], []
    for p in range(n_places):
        colour = rng.uniform(40, 215, size=3)
        freq, angle = rng.uniform(0.2, 0.8), rng.uniform(0, np.pi)
        pattern = 40 * np.sin(freq * (xx * np.cos(angle) + yy * np.sin(angle)))
        for k in range(per_place):
            img = colour[None, None, :] + pattern[..., None] + rng.normal(0, 12, size=(h, w, 3))
            frames.append(np.clip(img, 0, 255).astype(np.uint8))
            metas.append((p, k))
    order = rng.permutation(len(frames))
    return [frames[i] for i in order], [metas[i] for i in order]


def _push_env(learner, env, seed, n_places=4, per_place=6, id0=0):
    frames, metas = _place_frames(n_places, per_place, seed)
    for i, (f, (p, k)) in enumerate(zip(frames, metas)):
        learner.push(f, FrameMeta(id=id0 + i, stamp=float(i), env=env, index=100 * p + k))
    return frames, metas


def _params(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


# --------------------------------------------------------------------------- basics
def test_step_returns_none_until_trainable():
    lrn = _learner(min_frames=4)
    assert lrn.step() is None                         # no environment, empty memory
    lrn.begin_environment("a")
    assert lrn.step() is None
    rng = np.random.default_rng(0)
    for i in range(3):
        lrn.push(rng.integers(0, 255, (40, 48, 3), dtype=np.uint8), FrameMeta(id=i, stamp=i, index=100 * i))
    assert lrn.step() is None                         # fewer than min_frames
    lrn.push(rng.integers(0, 255, (40, 48, 3), dtype=np.uint8), FrameMeta(id=9, stamp=9, index=900))
    assert len(lrn.memory) == 4
    before = _params(lrn.model)
    assert lrn.step() is None                         # only negatives: no valid anchor
    assert lrn.version == 0
    assert all(torch.equal(before[k], v) for k, v in lrn.model.state_dict().items())


def test_step_terms_and_timings():
    lrn = _learner()
    _push_env(lrn, "a", seed=1)
    out = lrn.step()
    assert set(out) == {"triplet", "rmas", "rkd", "total"}
    assert out["rmas"] == 0.0 and out["rkd"] == 0.0   # first environment: nothing to protect
    assert out["total"] == pytest.approx(out["triplet"])
    assert 0.0 <= out["triplet"] <= 2.0 + 1.0          # cos in [-1, 1], margin 1
    assert set(lrn.last_timings) == {"sample", "forward", "penalty", "backward", "importance", "update", "step"}
    assert lrn.version == 1


def test_unknown_method_and_bad_arguments():
    with pytest.raises(KeyError, match="valid methods"):
        _learner(method="nope")
    with pytest.raises(ValueError, match="store"):
        _learner(store="disk")
    with pytest.raises(ValueError, match="freeze_stages"):
        _learner(store="features")
    with pytest.raises(ValueError, match="lr"):
        _learner(lr=0)
    with pytest.raises(TypeError, match="labeler"):
        LifelongLearner(dict(TINY), labeler=None)
    lrn = _learner()
    with pytest.raises(ValueError, match="active environment"):
        lrn.end_environment()
    with pytest.raises(TypeError, match="FrameMeta"):
        lrn.push(np.zeros((40, 48, 3), np.uint8), {"id": 1})


# --------------------------------------------------------------------------- learning
def test_finetune_learns_easy_places():
    lrn = _learner(method="finetune", lr=0.05, momentum=0.9, seed=3)
    frames, metas = _push_env(lrn, "a", seed=5, n_places=5, per_place=8)
    places = np.array([p for p, _ in metas])
    rng = np.random.default_rng(0)
    a, p, n = [], [], []
    for _ in range(60):                               # fixed evaluation triplets
        i = rng.integers(len(frames))
        same = np.nonzero((places == places[i]) & (np.arange(len(frames)) != i))[0]
        other = np.nonzero(places != places[i])[0]
        a.append(i), p.append(rng.choice(same)), n.append(rng.choice(other))

    def eval_loss():
        d = torch.from_numpy(lrn.embed(np.stack(frames)))
        return triplet_loss(d[a], d[p], d[n]).item()

    before = eval_loss()
    for _ in range(60):
        assert lrn.step() is not None
    after = eval_loss()
    print(f"eval triplet loss before {before:.4f} after {after:.4f}")
    assert after < 0.6 * before, (before, after)


# --------------------------------------------------------------------------- environments
def test_environment_boundary_consolidates_anchors_importance_and_teacher():
    lrn = _learner(method="airloop")
    _push_env(lrn, "a", seed=1)
    for _ in range(4):
        lrn.step()
    rmas, rkd = lrn.regularizers
    # every=4 (default): steps 1 of 4 accumulated
    assert rmas.omega is None and rkd.teachers == [] and rmas._count == 1 and rmas._calls == 4
    lrn.begin_environment("b")                        # ends "a" implicitly
    assert lrn.environments == ["a", "b"] and lrn.env_active
    assert len(lrn.memory) == 0                       # fresh buffer per environment
    trainable = dict(lrn.model.trainable_named_parameters())
    assert set(rmas.omega) == set(trainable)
    assert all((rmas.omega[k] >= 0).all() for k in trainable)
    assert any(rmas.omega[k].sum() > 0 for k in trainable)
    assert all(torch.equal(rmas.anchors[k], v) for k, v in trainable.items())
    teacher = rkd.teachers[0]
    assert all(torch.equal(a, b) for a, b in zip(teacher.state_dict().values(), lrn.model.state_dict().values()))
    _push_env(lrn, "b", seed=2, id0=100)
    out = lrn.step()
    # theta == theta* and the teacher is the same function: both penalties are exactly 0
    assert out["rmas"] == 0.0 and out["rkd"] == 0.0
    out = lrn.step()
    assert out["rmas"] > 0.0 and out["rkd"] > 0.0
    assert out["total"] == pytest.approx(out["triplet"] + out["rmas"] + out["rkd"], rel=1e-6)
    # the teacher did not move with the student
    assert not all(torch.equal(a, b) for a, b in zip(teacher.parameters(), lrn.model.parameters()))


def test_teacher_with_running_bn_statistics_differs_at_theta_star():
    # tiny has batch norm: an eval-mode teacher is another function than the training student
    lrn = _learner(method="rkd", method_options={"rkd": {"teacher_bn": "running"}})
    _push_env(lrn, "a", seed=1)
    lrn.step()
    lrn.begin_environment("b")
    _push_env(lrn, "b", seed=2, id0=100)
    assert lrn.step()["rkd"] > 0.0


def test_push_many_equals_single_pushes_and_validates():
    cfg = dict(TINY, freeze_stages=1)
    for store in ("frames", "features"):
        one = _learner(model_cfg=cfg, store=store)
        many = _learner(model_cfg=cfg, store=store)
        frames, metas = _place_frames(2, 3, seed=8)
        fm = [FrameMeta(id=i, stamp=float(i), env="a", index=100 * p + k) for i, (p, k) in enumerate(metas)]
        for f, m in zip(frames, fm):
            one.push(f, m)
        assert many.push_many(np.stack(frames), fm) == list(range(6))
        a, b = one.memory.items(np.arange(6)), many.memory.items(np.arange(6))
        if store == "frames":
            assert np.array_equal(a, b)
        else:   # batched vs single-image convolutions differ in the last float bits
            assert np.allclose(a.astype(np.float32), b.astype(np.float32), rtol=2e-3, atol=2e-3)
        assert np.array_equal(one.memory.relations, many.memory.relations)
    with pytest.raises(ValueError, match="len\\(metas\\)"):
        many.push_many(np.stack(frames[:2]), fm[:3])
    with pytest.raises(ValueError, match="push_many"):
        many.push(np.stack(frames[:2]), fm[0])
    gray = _learner()
    gray.push(np.full((40, 48), 7, np.uint8), FrameMeta(id=1, stamp=0.0, index=0))
    assert np.all(gray.memory.items([0]) == 7)


def test_frame_store_keeps_exactly_the_input_tensor():
    lrn = _learner()
    frames, _ = _push_env(lrn, "a", seed=1)
    from airloop_core.model import frames_to_tensor
    stored = frames_to_tensor(lrn.memory.items(np.arange(3)), SIZE)
    assert torch.equal(stored, frames_to_tensor(np.stack(frames[:3]), SIZE))


def test_reset_memory_per_env_false_keeps_frames():
    lrn = _learner(reset_memory_per_env=False, cross_env="negative")
    _push_env(lrn, "a", seed=1)
    lrn.begin_environment("b")
    assert len(lrn.memory) == 24


def test_mas_through_the_learner_sees_raw_descriptors():
    lrn = _learner(method="mas")
    _push_env(lrn, "a", seed=1)
    for _ in range(2):
        lrn.step()
    (mas,) = lrn.regularizers
    imp = mas.env_importance(lrn.model)
    assert sum(v.sum().item() for v in imp.values()) > 0
    snap, _ = lrn.snapshot_model()                    # deep copy does not drag the learner along
    assert not hasattr(snap, "memory")


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains_across_environments(method):
    lrn = _learner(method=method, min_frames=8, method_options={"rmas": {"every": 1}} if method in (
        "rmas", "airloop") else None)
    _push_env(lrn, "a", seed=1, n_places=3, per_place=4)
    first = lrn.step()
    lrn.begin_environment("b")
    _push_env(lrn, "b", seed=2, n_places=3, per_place=4, id0=100)
    lrn.step()
    out = lrn.step()
    terms = method_terms(method)
    assert set(out) == {"triplet", "total", *terms}
    assert all(np.isfinite(v) for v in out.values())
    assert all(first[t] == 0.0 for t in terms)        # first environment: nothing protected
    if method not in ("si",):                          # SI's Omega can be all-zero after one step
        assert all(out[t] > 0.0 for t in terms), out


def test_reference_variant_in_the_learner():
    lrn = _learner(variant="reference")
    rmas, rkd = lrn.regularizers
    assert (rmas.gram, rmas.power, rkd.distance_kind) == ("batch", 1, "smooth_l1")
    _run_two_envs(lrn)
    out = lrn.step()
    assert out["rkd"] > 0 and out["rmas"] > 0


def test_background_step_with_concurrent_push_and_snapshot():
    import threading
    lrn = _learner(method="rkd")
    _push_env(lrn, "a", seed=1)
    errors = []

    def train():
        try:
            for _ in range(6):
                lrn.step()
        except Exception as e:  # reported below
            errors.append(e)

    t = threading.Thread(target=train)
    t.start()
    frames, metas = _place_frames(2, 3, seed=9)
    versions = []
    for i, f in enumerate(frames):
        lrn.push(f, FrameMeta(id=500 + i, stamp=100.0 + i, env="a", index=1000 + i))
        snap, v = lrn.snapshot_model()
        versions.append(v)
        assert lrn.embed(f, model=snap).shape == (1, 32)
    t.join()
    assert not errors
    assert versions == sorted(versions) and lrn.version == 6 and len(lrn.memory) == 30


# --------------------------------------------------------------------------- inference
def test_embed_and_snapshot():
    lrn = _learner()
    frames, _ = _push_env(lrn, "a", seed=1)
    d = lrn.embed(np.stack(frames[:5]))
    assert d.shape == (5, 32) and d.dtype == np.float32
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    assert lrn.embed(frames[0]).shape == (1, 32)
    assert lrn.model.training                          # embed restores the training mode
    snap, version = lrn.snapshot_model()
    assert version == 0 and not snap.training
    lrn.step()
    assert lrn.version == 1
    # the snapshot keeps the old weights; embedding with it matches the pre-step model
    assert np.array_equal(lrn.embed(np.stack(frames[:5]), model=snap), d)
    assert not np.array_equal(lrn.embed(np.stack(frames[:5])), d)


def test_feature_store_matches_frame_store_up_to_float16():
    cfg = dict(TINY, freeze_stages=2)
    a = _learner(model_cfg=cfg, store="features", seed=4)
    b = _learner(model_cfg=cfg, store="frames", seed=4)
    assert a.memory.item_dtype == np.float16 and a.memory.item_shape == a.model.trunk_output_shape()
    for lrn in (a, b):
        _push_env(lrn, "a", seed=1)
    la, lb = a.step(), b.step()                       # same seed -> same triplets
    assert la["triplet"] == pytest.approx(lb["triplet"], abs=2e-3)
    # frozen stages are untouched by training in both
    for lrn in (a, b):
        assert all(not p.requires_grad for p in lrn.model.stages[:2].parameters())


def test_push_features_stores_what_push_would_store():
    from airloop_core.model.embed import trunk_features
    cfg = dict(TINY, freeze_stages=2)
    a = _learner(model_cfg=cfg, store="features", seed=4)
    b = _learner(model_cfg=cfg, store="features", seed=4)
    frames, metas = _push_env(a, "a", seed=1)
    b.begin_environment("a")
    slots = [b.push_features(trunk_features(b.model, f)[0], FrameMeta(id=i, stamp=float(i), env="a", index=100 * p + k))
             for i, (f, (p, k)) in enumerate(zip(frames, metas))]
    np.testing.assert_array_equal(b.memory.items(slots), a.memory.items(slots))
    assert b.step()["triplet"] == pytest.approx(a.step()["triplet"], abs=1e-6)  # same seed, same items


def test_push_features_bad_input_is_named():
    meta = FrameMeta(id=1, stamp=1.0, env="a")
    frames_store = _learner()
    with pytest.raises(ValueError, match="store='features'"):
        frames_store.push_features(np.zeros((4, 2, 2), np.float16), meta)
    lrn = _learner(model_cfg=dict(TINY, freeze_stages=2), store="features")
    shape = lrn.model.trunk_output_shape()
    with pytest.raises(ValueError, match=r"shape"):
        lrn.push_features(np.zeros((shape[0], shape[1] + 1, shape[2]), np.float16), meta)
    with pytest.raises(ValueError, match="float"):
        lrn.push_features(np.zeros(shape, np.int64), meta)
    with pytest.raises(TypeError, match="FrameMeta"):
        lrn.push_features(np.zeros(shape, np.float16), {"id": 1})
    assert len(lrn.memory) == 0  # nothing half-stored


# --------------------------------------------------------------------------- checkpoints
def _run_two_envs(lrn, steps_a=3, steps_b=2):
    _push_env(lrn, "a", seed=1)
    for _ in range(steps_a):
        lrn.step()
    lrn.begin_environment("b")
    _push_env(lrn, "b", seed=2, id0=100)
    for _ in range(steps_b):
        lrn.step()


@pytest.mark.parametrize("method,kw", [
    ("airloop", {}),
    ("si", {"momentum": 0.9}),
    ("ifgir", {"model_cfg": dict(TINY, freeze_stages=1), "store": "features"}),
    ("airloop", {"negative_pool": 4}),   # the mining descriptors travel with the memory
])
def test_checkpoint_resume_is_bit_exact(tmp_path, method, kw):
    ref = _learner(method=method, **kw)
    _run_two_envs(ref)
    path = tmp_path / "ckpt.pt"
    ref.save(path, include_memory=True)
    want = [ref.step() for _ in range(4)]
    ref.end_environment()
    ref.begin_environment("c")
    _push_env(ref, "c", seed=3, id0=200)
    want += [ref.step() for _ in range(2)]

    back = LifelongLearner.load(path)
    assert back.version == 2 + 3 and back.env_name == "b" and back.environments == ["a", "b"]
    got = [back.step() for _ in range(4)]
    back.end_environment()
    back.begin_environment("c")
    _push_env(back, "c", seed=3, id0=200)
    got += [back.step() for _ in range(2)]
    assert all(w is not None for w in want)
    assert got == want                                # every float identical
    for (k, v), (k2, v2) in zip(ref.model.state_dict().items(), back.model.state_dict().items()):
        assert k == k2 and torch.equal(v, v2), k
    for r1, r2 in zip(ref.regularizers, back.regularizers):
        s1, s2 = r1.state_dict(), r2.state_dict()
        assert s1.keys() == s2.keys()


def test_checkpoint_without_memory_loads_into_a_learner(tmp_path):
    lrn = _learner()
    _run_two_envs(lrn)
    lrn.save(tmp_path / "m.pt")
    state = load_checkpoint(tmp_path / "m.pt")
    assert state["memory"] is None and state["config"]["model"]["backbone"] == "tiny"
    other = _learner()
    other.load_state_dict(load_checkpoint(tmp_path / "m.pt"))
    assert other.version == lrn.version and len(other.memory) == 0
    assert all(torch.equal(a, b) for a, b in zip(other.model.parameters(), lrn.model.parameters()))
    rmas = other.regularizers[0]
    assert rmas.omega is not None and len(other.regularizers[1].teachers) == 0  # teachers rebuilt lazily
    assert len(other.regularizers[1]._pending) == 1


def test_checkpoint_refuses_other_backbone_or_config(tmp_path):
    lrn = _learner()
    lrn.save(tmp_path / "c.pt")
    with pytest.raises(ValueError, match="backbone"):
        LifelongLearner.load(tmp_path / "c.pt", expect_model_cfg={"backbone": "efficientnet_lite0"})
    with pytest.raises(ValueError, match="dim"):
        _learner(model_cfg=dict(TINY, dim=16)).load_state_dict(load_checkpoint(tmp_path / "c.pt"))
    with pytest.raises(ValueError, match="method"):
        _learner(method="rkd").load_state_dict(load_checkpoint(tmp_path / "c.pt"))
    LifelongLearner.load(tmp_path / "c.pt", expect_model_cfg=dict(TINY))   # matching: fine


def test_checkpoint_refuses_truncated_or_corrupt_files(tmp_path):
    lrn = _learner()
    path = tmp_path / "good.pt"
    lrn.save(path, include_memory=True)
    blob = path.read_bytes()
    assert blob.startswith(MAGIC)
    for name, data in [("trunc.pt", blob[: len(blob) // 2]), ("hdr.pt", blob[:10]),
                       ("flip.pt", blob[:-100] + bytes([blob[-100] ^ 0xFF]) + blob[-99:]),
                       ("junk.pt", b"PK\x03\x04 not ours")]:
        bad = tmp_path / name
        bad.write_bytes(data)
        with pytest.raises(ValueError, match=name):
            LifelongLearner.load(bad)
    with pytest.raises(FileNotFoundError):
        LifelongLearner.load(tmp_path / "missing.pt")
    # atomic save: no temporary files are left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["good.pt", "trunc.pt", "hdr.pt", "flip.pt", "junk.pt"])


# --------------------------------------------------------------------------- negative mining
def _fixed_draw(lrn):
    """The learner's next draw, returned again at every call (the candidates the test knows)."""
    drawn = lrn.sampler.draw(lrn.memory)
    lrn.sampler.draw = lambda memory, n=None: drawn
    return drawn


@pytest.mark.parametrize("kw", [{}, {"model_cfg": dict(TINY, freeze_stages=1), "store": "features"}])
def test_a_pool_trains_on_the_candidate_most_like_its_anchor(kw):
    lrn = _learner(method="finetune", negative_pool=6, bn_mode="frozen", **kw)
    _push_env(lrn, "a", seed=1)
    a, p, cands = _fixed_draw(lrn)
    rng = np.random.default_rng(0)
    n = len(lrn.memory)
    d = rng.normal(size=(n, 32)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert lrn.memory.set_descriptors(np.arange(n), lrn.memory.ids, d) == n
    want = cands[np.arange(len(a)), np.argmax(np.einsum("nkd,nd->nk", d[cands], d[a]), axis=1)]
    lrn.model.eval()
    with torch.no_grad():
        before = lrn.model.head(lrn._items_to_input(lrn.memory.items(np.arange(n))) if lrn.store == "features"
                                else lrn.model.trunk(lrn._items_to_input(lrn.memory.items(np.arange(n))))).numpy()
    assert lrn.step() is not None
    np.testing.assert_array_equal(lrn.last_triplets, np.stack([a, p, want]))
    # the step's items now hold the step's own descriptors (the model before its update); the rest keep theirs
    kept = lrn.memory.descriptors(np.arange(n))
    used = np.unique(lrn.last_triplets)
    np.testing.assert_allclose(kept[used], before[used], atol=1e-5)
    rest = np.setdiff1d(np.arange(n), used)
    np.testing.assert_array_equal(kept[rest], d[rest])


def test_a_pool_describes_the_candidates_the_memory_has_no_descriptor_for():
    # BatchNorm trained: the candidates are described in eval mode, so the running statistics move
    # with the step alone, as in a twin whose memory already had those descriptors.
    lrn, twin = (_learner(method="finetune", negative_pool=6) for _ in range(2))
    for x in (lrn, twin):
        _push_env(x, "a", seed=1)
    a, p, cands = _fixed_draw(lrn)
    twin.sampler.draw = lrn.sampler.draw
    n = len(lrn.memory)
    assert lrn.memory.descriptors(np.arange(n)) is None
    lrn.model.eval()
    with torch.no_grad():
        d = lrn.model(lrn._items_to_input(lrn.memory.items(np.arange(n)))).numpy()
    twin.memory.set_descriptors(np.arange(n), twin.memory.ids, d)
    want = cands[np.arange(len(a)), np.argmax(np.einsum("nkd,nd->nk", d[cands], d[a]), axis=1)]
    assert lrn.step() is not None and twin.step() is not None
    np.testing.assert_array_equal(lrn.last_triplets[2], want)
    np.testing.assert_array_equal(twin.last_triplets, lrn.last_triplets)
    assert np.isfinite(lrn.memory.descriptors(np.unique(np.concatenate([a, cands.ravel()])))).all()
    for (k, v), (k2, v2) in zip(lrn.model.state_dict().items(), twin.model.state_dict().items()):
        assert k == k2 and torch.equal(v, v2), k
