"""Invariants of SimilarityMemory: FIFO order, S = brute-force labels, validation, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.memory import (
    NEGATIVE,
    POSITIVE,
    UNKNOWN,
    FrameMeta,
    FrameOffsetLabeler,
    PoseLabeler,
    SimilarityMemory,
    stack_metas,
)

SHAPE = (6, 8, 3)


def item(k: int) -> np.ndarray:
    return np.full(SHAPE, k % 256, dtype=np.uint8)


def random_metas(n: int, seed: int, env: str = "e") -> list[FrameMeta]:
    """Frames in a 60 m square with random headings; every 7th has no pose/index."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        yaw = rng.uniform(-math.pi, math.pi)
        pose = np.r_[rng.uniform(0, 60, 2), 0.0, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
        has = k % 7 != 3
        out.append(
            FrameMeta(
                id=k,
                stamp=0.1 * k,
                env=env,
                pose=pose if has else None,
                index=int(rng.integers(0, 40)) if has else None,
            )
        )
    return out


def brute_force(labeler, metas) -> np.ndarray:
    """S computed pair by pair with independent single-frame labeler calls."""
    n = len(metas)
    S = np.full((n, n), UNKNOWN, dtype=np.int8)
    for i in range(n):
        for j in range(n):
            if i != j:
                S[i, j] = labeler.label(metas[i], stack_metas([metas[j]]))[0]
    return S


def test_fifo_order_after_wrap_around():
    m = SimilarityMemory(5, SHAPE, np.uint8, FrameOffsetLabeler())
    assert len(m) == 0 and m.fifo_slots().tolist() == []
    slots = [m.push(item(k), FrameMeta(id=k, stamp=float(k), index=k)) for k in range(12)]
    assert slots == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1]
    assert len(m) == 5 and m.pushes == 12
    order = m.fifo_slots()
    assert order.tolist() == [2, 3, 4, 0, 1]
    assert [m.meta(s).id for s in order] == [7, 8, 9, 10, 11]
    np.testing.assert_array_equal(m.items(order)[:, 0, 0, 0], [7, 8, 9, 10, 11])


@pytest.mark.parametrize("labeler", [PoseLabeler(), FrameOffsetLabeler(), PoseLabeler(15.0, 60.0, 30.0, 90.0, planar=True)])
def test_relations_match_brute_force_after_many_pushes(labeler):
    cap = 23
    metas = random_metas(97, seed=1)
    m = SimilarityMemory(cap, SHAPE, np.uint8, labeler)
    for k, meta in enumerate(metas):
        m.push(item(k), meta)
        if k in (5, 22, 23, 60, 96):  # before/at/after first wrap and later
            S = m.relations
            assert np.array_equal(S, S.T)
            assert np.all(np.diag(S) == UNKNOWN)
            stored = [metas[int(i)] for i in m.ids]
            np.testing.assert_array_equal(S, brute_force(labeler, stored))
            np.testing.assert_array_equal(m.positive_counts, (S == POSITIVE).sum(1))
            np.testing.assert_array_equal(m.negative_counts, (S == NEGATIVE).sum(1))
    # all three classes really occur, so the comparison above is not vacuous
    assert {int(v) for v in np.unique(m.relations)} == {-1, 0, 1}


def test_relations_view_is_read_only_and_by_slot():
    m = SimilarityMemory(4, SHAPE, np.uint8, FrameOffsetLabeler(1, 3))
    for k, idx in enumerate([0, 1, 10, 2]):
        m.push(item(k), FrameMeta(id=k, stamp=0.0, index=idx))
    S = m.relations
    assert S.shape == (4, 4) and S.dtype == np.int8
    assert S[0, 1] == POSITIVE and S[1, 3] == POSITIVE and S[0, 3] == UNKNOWN and S[0, 2] == NEGATIVE
    with pytest.raises(ValueError):
        S[0, 1] = 0
    # overwriting slot 0 (index 0 -> 11) relabels its row and column
    m.push(item(4), FrameMeta(id=4, stamp=0.0, index=11))
    S = m.relations
    assert S[0, 2] == POSITIVE and S[0, 1] == NEGATIVE and S[0, 3] == NEGATIVE and S[0, 0] == UNKNOWN
    assert m.positive_counts.tolist() == [1, 1, 1, 1]


@pytest.mark.parametrize(
    "policy, expected", [("unknown", UNKNOWN), ("negative", NEGATIVE), ("label", POSITIVE)]
)
def test_cross_env_policies(policy, expected):
    m = SimilarityMemory(6, SHAPE, np.uint8, FrameOffsetLabeler(), cross_env=policy)
    m.push(item(0), FrameMeta(id=0, stamp=0.0, env="summer", index=10))
    m.push(item(1), FrameMeta(id=1, stamp=0.0, env="summer", index=11))
    m.push(item(2), FrameMeta(id=2, stamp=0.0, env="winter", index=10))
    S = m.relations
    assert S[0, 1] == POSITIVE  # same environment: always labelled
    assert S[2, 0] == expected and S[2, 1] == expected
    np.testing.assert_array_equal(m.negative_counts, (S == NEGATIVE).sum(1))
    assert m.meta(2).env == "winter"


def test_validation_errors_leave_memory_untouched():
    m = SimilarityMemory(3, SHAPE, np.uint8, PoseLabeler())
    good = FrameMeta(id=0, stamp=0.0, pose=np.r_[0, 0, 0, 0, 0, 0, 1.0])
    m.push(item(0), good)
    before = m.state_dict()
    cases = [
        (np.zeros((6, 8), np.uint8), good, ValueError, r"shape must be \(6, 8, 3\), got \(6, 8\)"),
        (np.zeros(SHAPE, np.float32), good, ValueError, "dtype must be uint8, got float32"),
        (item(1), FrameMeta(id=1, stamp=0.0, pose=np.r_[np.nan, 0, 0, 0, 0, 0, 1]), ValueError, "meta.pose"),
        (item(1), FrameMeta(id=1, stamp=0.0, pose=np.r_[0, np.inf, 0, 0, 0, 0, 1]), ValueError, "NaN/inf"),
        (item(1), FrameMeta(id=1, stamp=0.0, pose=np.zeros(7)), ValueError, "zero norm"),
        (item(1), FrameMeta(id=1, stamp=0.0, pose=np.zeros(6)), ValueError, r"\(7,\)"),
        (item(1), FrameMeta(id=1, stamp=float("nan")), ValueError, "stamp"),
        (item(1), FrameMeta(id=-1, stamp=0.0), ValueError, "meta.id"),
        (item(1), FrameMeta(id=1, stamp=0.0, index=1.5), ValueError, "meta.index"),
        (item(1), {"id": 1}, TypeError, "FrameMeta"),
    ]
    for it, meta, exc, msg in cases:
        with pytest.raises(exc, match=msg):
            m.push(it, meta)
    after = m.state_dict()
    assert len(m) == 1 and m.pushes == 1
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])


def test_failing_labeler_leaves_memory_untouched():
    class Broken(FrameOffsetLabeler):
        def label(self, new, stored):
            if new.index == 99:
                raise RuntimeError("labeler failed")
            return super().label(new, stored)

    m = SimilarityMemory(2, SHAPE, np.uint8, Broken())
    m.push(item(0), FrameMeta(id=0, stamp=0.0, index=0))
    m.push(item(1), FrameMeta(id=1, stamp=0.0, index=1))
    with pytest.raises(RuntimeError):
        m.push(item(2), FrameMeta(id=2, stamp=0.0, index=99))
    assert m.fifo_slots().tolist() == [0, 1] and m.meta(0).id == 0
    assert m.relations[0, 1] == POSITIVE and m.positive_counts.tolist() == [1, 1]


def test_constructor_errors():
    with pytest.raises(TypeError, match="item_shape"):
        SimilarityMemory(10, labeler=PoseLabeler())
    with pytest.raises(TypeError, match="labeler"):
        SimilarityMemory(10, SHAPE)
    with pytest.raises(ValueError, match="capacity"):
        SimilarityMemory(0, SHAPE, labeler=PoseLabeler())
    with pytest.raises(ValueError, match="cross_env"):
        SimilarityMemory(10, SHAPE, labeler=PoseLabeler(), cross_env="maybe")


def test_meta_items_and_clear():
    m = SimilarityMemory(3, (4, 2, 2), np.float16, FrameOffsetLabeler())
    pose = np.r_[1.0, 2, 3, 0, 0, 0, 2.0]  # quaternion normalised on push
    feat = np.arange(16, dtype=np.float16).reshape(4, 2, 2)
    m.push(feat, FrameMeta(id=2**63 + 5, stamp=12.5, env="office", pose=pose, index=None))
    got = m.meta(0)
    assert got.id == 2**63 + 5 and got.stamp == 12.5 and got.env == "office" and got.index is None
    np.testing.assert_allclose(got.pose, [1, 2, 3, 0, 0, 0, 1])
    assert got.depth is None
    np.testing.assert_array_equal(m.items([0, 0]), np.stack([feat, feat]))
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        m.items([1])
    with pytest.raises(ValueError, match="integers"):
        m.items([0.0])
    m.push(feat, FrameMeta(id=3, stamp=1.0, index=4))
    assert m.meta(1).pose is None and m.meta(1).index == 4
    m.clear()
    assert len(m) == 0 and m.relations.shape == (0, 0) and m.pushes == 0
    m.push(feat, FrameMeta(id=9, stamp=0.0, index=0))
    assert m.fifo_slots().tolist() == [0] and m.meta(0).id == 9


def test_state_dict_round_trip_through_npz(tmp_path):
    metas = random_metas(40, seed=4)
    lab = PoseLabeler(10.0, 40.0, 20.0, 90.0)
    a = SimilarityMemory(17, SHAPE, np.uint8, lab)
    for k, meta in enumerate(metas[:30]):
        a.push(item(k), meta)
    path = tmp_path / "mem.npz"
    np.savez(path, **a.state_dict())
    with np.load(path, allow_pickle=False) as f:
        sd = {k: f[k] for k in f.files}
    b = SimilarityMemory(17, SHAPE, np.uint8, PoseLabeler(10.0, 40.0, 20.0, 90.0))
    b.load_state_dict(sd)
    assert len(b) == len(a) and b.pushes == 30
    np.testing.assert_array_equal(b.fifo_slots(), a.fifo_slots())
    np.testing.assert_array_equal(b.relations, a.relations)
    np.testing.assert_array_equal(b.positive_counts, a.positive_counts)
    # both continue identically
    for k, meta in enumerate(metas[30:], start=30):
        assert a.push(item(k), meta) == b.push(item(k), meta)
    np.testing.assert_array_equal(b.relations, a.relations)
    np.testing.assert_array_equal(b.items(b.fifo_slots()), a.items(a.fifo_slots()))
    assert [b.meta(s) .id for s in b.fifo_slots()] == [a.meta(s).id for s in a.fifo_slots()]


def test_load_state_dict_refuses_mismatch():
    a = SimilarityMemory(5, SHAPE, np.uint8, FrameOffsetLabeler())
    a.push(item(0), FrameMeta(id=0, stamp=0.0, index=0))
    sd = a.state_dict()
    with pytest.raises(ValueError, match="capacity"):
        SimilarityMemory(6, SHAPE, np.uint8, FrameOffsetLabeler()).load_state_dict(sd)
    with pytest.raises(ValueError, match="item_shape"):
        SimilarityMemory(5, (6, 8, 1), np.uint8, FrameOffsetLabeler()).load_state_dict(sd)
    with pytest.raises(ValueError, match="labeler"):
        SimilarityMemory(5, SHAPE, np.uint8, FrameOffsetLabeler(2, 3)).load_state_dict(sd)
    SimilarityMemory(5, SHAPE, np.uint8, FrameOffsetLabeler(2, 3)).load_state_dict(sd, strict_labeler=False)
    bad = dict(sd)
    del bad["relations"]
    with pytest.raises(KeyError, match="relations"):
        SimilarityMemory(5, SHAPE, np.uint8, FrameOffsetLabeler()).load_state_dict(bad)
    bad = dict(sd, items=np.zeros((2,) + SHAPE, np.uint8))
    with pytest.raises(ValueError, match="items"):
        SimilarityMemory(5, SHAPE, np.uint8, FrameOffsetLabeler()).load_state_dict(bad)


def test_mark_positive_sets_one_pair_and_keeps_counts():
    metas = random_metas(30, seed=4)
    m = SimilarityMemory(30, SHAPE, np.uint8, PoseLabeler())
    for k, meta in enumerate(metas):
        m.push(item(k), meta)
    S = m.relations
    i, j = map(int, np.argwhere(S == NEGATIVE)[0])  # a pair the poses call negative
    a, b = int(m.ids[i]), int(m.ids[j])
    before = m.relations.copy()
    assert m.mark_positive(a, b)
    after = m.relations
    assert after[i, j] == POSITIVE and after[j, i] == POSITIVE
    changed = np.argwhere(after != before)
    assert sorted(map(tuple, changed.tolist())) == sorted([(i, j), (j, i)])
    np.testing.assert_array_equal(m.positive_counts, (after == POSITIVE).sum(1))
    np.testing.assert_array_equal(m.negative_counts, (after == NEGATIVE).sum(1))
    # unknown id or the same frame: nothing changes
    assert not m.mark_positive(a, 10_000) and not m.mark_positive(a, a)
    np.testing.assert_array_equal(m.relations, after)


@pytest.mark.parametrize("policy", ["unknown", "label"])
def test_update_poses_equals_pushing_with_the_new_poses(policy):
    labeler = PoseLabeler()
    metas = random_metas(40, seed=5) + random_metas(10, seed=6, env="other")
    metas = [FrameMeta(id=k, stamp=mt.stamp, env=mt.env, pose=mt.pose) for k, mt in enumerate(metas)]
    m = SimilarityMemory(50, SHAPE, np.uint8, labeler, cross_env=policy)
    for k, meta in enumerate(metas):
        m.push(item(k), meta)
    rng = np.random.default_rng(0)
    moved = [3, 17, 44]
    new_poses = []
    for k in moved:
        yaw = rng.uniform(-math.pi, math.pi)
        new_poses.append(np.r_[rng.uniform(0, 60, 2), 0.0, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
    before = m.relations.copy()
    assert m.update_poses(moved + [999], new_poses + [new_poses[0]]) == 3
    relabelled = list(metas)
    for k, p in zip(moved, new_poses):
        relabelled[k] = FrameMeta(id=k, stamp=metas[k].stamp, env=metas[k].env, pose=p)
    fresh = SimilarityMemory(50, SHAPE, np.uint8, labeler, cross_env=policy)
    for k, meta in enumerate(relabelled):
        fresh.push(item(k), meta)
    assert not np.array_equal(before, fresh.relations)  # the new poses do change labels
    np.testing.assert_array_equal(m.relations, fresh.relations)
    np.testing.assert_array_equal(m.positive_counts, fresh.positive_counts)
    np.testing.assert_array_equal(m.negative_counts, fresh.negative_counts)
    np.testing.assert_allclose(m.meta(m.slot_of(17)).pose, new_poses[1])


def test_update_poses_refuses_bad_input_unchanged():
    metas = random_metas(10, seed=7)
    m = SimilarityMemory(10, SHAPE, np.uint8, PoseLabeler())
    for k, meta in enumerate(metas):
        m.push(item(k), meta)
    before = m.relations.copy()
    with pytest.raises(ValueError, match="shape"):
        m.update_poses([0, 1], np.zeros((1, 7)))
    with pytest.raises(ValueError, match=r"poses\[1\]"):
        m.update_poses([0, 1], [[0, 0, 0, 0, 0, 0, 1], [np.nan, 0, 0, 0, 0, 0, 1]])
    np.testing.assert_array_equal(m.relations, before)
    np.testing.assert_allclose(m.meta(0).pose, metas[0].pose)


def test_share_negatives_makes_a_verified_older_view_an_anchor_of_its_own():
    """A frame of another environment (UNKNOWN to today's by the labeler) inherits the query's negatives."""
    from airloop_core.memory import FrameMeta, PoseLabeler, SimilarityMemory
    from airloop_core.memory.relations import NEGATIVE, POSITIVE, UNKNOWN
    from airloop_core.memory.sampler import TripletSampler
    mem = SimilarityMemory(8, (2,), np.uint8, PoseLabeler(pos_dist_m=1.0, neg_dist_m=5.0))
    for i, x in enumerate([0.0, 0.5, 10.0, 20.0]):
        mem.push(np.zeros(2, np.uint8), FrameMeta(id=i, stamp=float(i), env="today", pose=[x, 0, 0, 0, 0, 0, 1]))
    mem.push(np.zeros(2, np.uint8), FrameMeta(id=100, stamp=0.5, env="yesterday", pose=[50, 0, 0, 0, 0, 0, 1]))
    old = mem.slot_of(100)
    assert (mem.relations[old, :4] == UNKNOWN).all()
    assert old not in TripletSampler().valid_anchors(mem)
    assert mem.mark_positive(0, 100)
    before = mem.negative_counts[mem.slot_of(2)]
    assert mem.share_negatives(0, 100) == 2  # frames 2 and 3 are far from 0, frame 1 is its neighbour
    r = mem.relations
    assert r[old, mem.slot_of(2)] == r[old, mem.slot_of(3)] == NEGATIVE and r[old, mem.slot_of(1)] == UNKNOWN
    assert r[old, mem.slot_of(0)] == POSITIVE and (r == r.T).all()
    assert mem.negative_counts[old] == 2 and mem.negative_counts[mem.slot_of(2)] == before + 1
    assert old in TripletSampler().valid_anchors(mem)
    assert mem.share_negatives(0, 100) == 0 and mem.share_negatives(0, 999) == 0  # idempotent; unknown id


def test_descriptors_belong_to_the_frame_in_the_slot():
    m = SimilarityMemory(3, SHAPE, np.uint8, FrameOffsetLabeler())
    for k in range(3):
        m.push(item(k), FrameMeta(id=10 + k, stamp=float(k), index=k))
    assert m.descriptors(np.arange(3)) is None                       # none set yet
    d = np.eye(3, 5, dtype=np.float32)
    assert m.set_descriptors([0, 1, 2], [10, 11, 99], d) == 2         # slot 2 holds id 12, not 99
    got = m.descriptors(np.arange(3))
    np.testing.assert_array_equal(got[:2], d[:2])
    assert np.isnan(got[2]).all()
    m.push(item(3), FrameMeta(id=13, stamp=3.0, index=3))             # overwrites slot 0
    got = m.descriptors(np.arange(3))
    assert np.isnan(got[0]).all() and np.array_equal(got[1], d[1])
    assert m.set_descriptors([0], [10], d[:1]) == 0                   # id 10 left with its slot
    m.clear()
    m.push(item(0), FrameMeta(id=11, stamp=0.0, index=0))
    assert m.descriptors(np.arange(1)) is None                        # clear forgets them


def test_set_descriptors_refuses_bad_input_unchanged():
    m = SimilarityMemory(2, SHAPE, np.uint8, FrameOffsetLabeler())
    for k in range(2):
        m.push(item(k), FrameMeta(id=k, stamp=float(k), index=k))
    m.set_descriptors([0], [0], np.ones((1, 4)))
    for slots, ids, d, match in [([0, 1], [0], np.ones((2, 4)), "slots and ids"),
                                 ([1], [1], np.full((1, 4), np.nan), "finite"),
                                 ([1], [1], np.ones((1, 3)), "dimension")]:
        with pytest.raises(ValueError, match=match):
            m.set_descriptors(slots, ids, d)
    assert np.isnan(m.descriptors(np.array([1]))).all()



def test_descriptors_travel_with_the_state_and_a_state_without_them_loads_with_none():
    m = SimilarityMemory(3, SHAPE, np.uint8, FrameOffsetLabeler())
    for k in range(2):
        m.push(item(k), FrameMeta(id=k, stamp=float(k), index=k))
    m.set_descriptors([1], [1], np.full((1, 4), 0.5))
    sd = m.state_dict()
    back = SimilarityMemory(3, SHAPE, np.uint8, FrameOffsetLabeler())
    back.load_state_dict(sd)
    got = back.descriptors(np.arange(2))
    assert np.isnan(got[0]).all() and np.array_equal(got[1], np.full(4, 0.5, np.float32))
    back.push(item(2), FrameMeta(id=2, stamp=2.0, index=2))          # a new slot has none
    assert np.isnan(back.descriptors(np.array([2]))).all()
    del sd["descriptors"]
    back.load_state_dict(sd)
    assert back.descriptors(np.arange(2)) is None
    sd["descriptors"] = np.ones((5, 4))
    with pytest.raises(ValueError, match="descriptors"):
        back.load_state_dict(sd)
    assert back.descriptors(np.arange(2)) is None                     # refused: unchanged
