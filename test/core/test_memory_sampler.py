"""TripletSampler: only labelled pairs, valid anchors, uniformity, seeding and bit-exact resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from airloop_core.memory import (
    NEGATIVE,
    POSITIVE,
    FrameMeta,
    FrameOffsetLabeler,
    SimilarityMemory,
    TripletSampler,
)

SHAPE = (2, 2, 3)


def memory_with(indices, capacity=None, labeler=None) -> SimilarityMemory:
    m = SimilarityMemory(capacity or len(indices), SHAPE, np.uint8, labeler or FrameOffsetLabeler())
    for k, idx in enumerate(indices):
        m.push(np.zeros(SHAPE, np.uint8), FrameMeta(id=k, stamp=float(k), index=idx))
    return m


def test_empty_or_unlabelled_memory_gives_none():
    s = TripletSampler(seed=0)
    assert s.sample(memory_with([], capacity=4)) is None
    assert s.sample(memory_with([0, 1, 2])) is None  # positives only
    assert s.sample(memory_with([0, 10, 20])) is None  # negatives only
    assert s.sample(memory_with([None, None])) is None  # unknown only
    # None consumes no randomness: the next draw equals a fresh sampler's
    m = memory_with([0, 1, 10])
    np.testing.assert_array_equal(s.sample(m)[0], TripletSampler(seed=0).sample(m)[0])


def test_triplets_are_labelled_and_anchor_valid():
    rng = np.random.default_rng(0)
    idx = [int(v) if rng.random() > 0.1 else None for v in rng.integers(0, 60, 300)]
    m = memory_with(idx, capacity=120)  # wrapped around
    S = m.relations
    valid = set(np.nonzero(((S == POSITIVE).sum(1) > 0) & ((S == NEGATIVE).sum(1) > 0))[0].tolist())
    s = TripletSampler(seed=3, triplets_per_step=4)
    for _ in range(300):
        a, p, n = s.sample(m)
        assert a.shape == p.shape == n.shape == (4,) and a.dtype == np.int64
        assert np.all(S[a, p] == POSITIVE) and np.all(S[a, n] == NEGATIVE)
        assert np.all(a != p) and np.all(a != n)
        assert set(a.tolist()) <= valid
    a, p, n = s.sample(m, 64)
    assert a.shape == (64,)


def test_anchor_never_its_own_positive():
    # two identical indices: each is the other's only positive, never itself
    m = memory_with([5, 5, 50])
    s = TripletSampler(seed=1)
    a, p, n = s.sample(m, 500)
    assert set(zip(a.tolist(), p.tolist())) == {(0, 1), (1, 0)}
    assert np.all(n == 2)


def test_uniform_choices():
    # slot 0 (index 0) has positives 1, 2, 3 and negatives 4, 5; slots 1..3 also
    # have positives and negatives, slots 4, 5 have positives (each other) too.
    m = memory_with([0, 2, 4, 3, 20, 21], labeler=FrameOffsetLabeler(4, 5))
    s = TripletSampler(seed=11)
    a, p, n = s.sample(m, 60000)
    valid = np.nonzero((m.positive_counts > 0) & (m.negative_counts > 0))[0]
    assert valid.tolist() == [0, 1, 2, 3, 4, 5]
    counts = np.bincount(a, minlength=6)
    assert np.all(np.abs(counts - 10000) < 500)  # 5 sigma ~ 456
    sel = a == 0
    pc = np.bincount(p[sel], minlength=6)[1:4]
    nc = np.bincount(n[sel], minlength=6)[4:6]
    assert np.all(np.abs(pc - sel.sum() / 3) < 5 * np.sqrt(sel.sum() * 2 / 9))
    assert np.all(np.abs(nc - sel.sum() / 2) < 5 * np.sqrt(sel.sum() / 4))


def test_seeded_reproducibility_and_resume():
    m = memory_with(list(range(0, 200, 2)))
    a1 = TripletSampler(seed=7).sample(m, 8)
    a2 = TripletSampler(seed=7).sample(m, 8)
    for x, y in zip(a1, a2):
        np.testing.assert_array_equal(x, y)
    other = TripletSampler(seed=8).sample(m, 8)
    assert not all(np.array_equal(x, y) for x, y in zip(a1, other))

    s = TripletSampler(seed=7)
    for _ in range(5):
        s.sample(m)
    sd = json.loads(json.dumps(s.state_dict()))  # plain-Python, JSON-serialisable
    expected = [s.sample(m) for _ in range(10)]
    r = TripletSampler(seed=999, triplets_per_step=1)
    r.load_state_dict(sd)
    assert r.seed == 7 and r.triplets_per_step == 4
    for e in expected:
        for x, y in zip(e, r.sample(m)):
            np.testing.assert_array_equal(x, y)


def test_sampler_validation():
    with pytest.raises(ValueError, match="triplets_per_step"):
        TripletSampler(triplets_per_step=0)
    with pytest.raises(ValueError, match="n must be"):
        TripletSampler().sample(memory_with([0, 1, 10]), 0)
    with pytest.raises(KeyError, match="rng_state"):
        TripletSampler().load_state_dict({"seed": 0, "triplets_per_step": 4})


def test_a_pool_of_one_draws_what_sample_draws():
    m = memory_with([0, 2, 4, 3, 20, 21, 40, 41], labeler=FrameOffsetLabeler(4, 5))
    s, t = TripletSampler(seed=5), TripletSampler(seed=5)
    for _ in range(20):
        a, p, c = s.draw(m)
        got = t.sample(m)
        assert c.shape == (4, 1)
        for x, y in zip((a, p, c[:, 0]), got):
            np.testing.assert_array_equal(x, y)


def test_a_pool_draws_negatives_of_each_anchor_uniformly():
    # slot 0 (index 0) has negatives 4..7 (indices 20, 21, 40, 41)
    m = memory_with([0, 2, 4, 3, 20, 21, 40, 41], labeler=FrameOffsetLabeler(4, 5))
    s = TripletSampler(seed=2, negative_pool=6)
    a, p, c = s.draw(m, 4000)
    assert c.shape == (4000, 6) and c.dtype == np.int64
    S = m.relations
    assert np.all(S[a[:, None], c] == NEGATIVE) and np.all(S[a, p] == POSITIVE)
    sel = c[a == 0].ravel()
    counts = np.bincount(sel, minlength=8)[4:8]
    assert np.all(np.abs(counts - sel.size / 4) < 5 * np.sqrt(sel.size * 3 / 16))


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_a_bad_pool_is_refused(bad):
    with pytest.raises(ValueError, match="negative_pool"):
        TripletSampler(negative_pool=bad)
