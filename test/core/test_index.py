"""DescriptorIndex: exact top-k vs numpy, temporal exclusion, re-embedding, state."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from airloop_core.index import DescriptorIndex, Match

DIM = 24


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _brute(db, ids, stamps, q, k, eligible=None):
    """Independent numpy top-k over the eligible rows (cosine)."""
    s = _unit(db.astype(np.float64)) @ _unit(q.astype(np.float64))
    if eligible is not None:
        s = np.where(eligible, s, -np.inf)
    order = np.argsort(-s, kind="stable")[:k]
    order = order[np.isfinite(s[order])]
    return [(int(ids[i]), float(stamps[i]), float(s[i])) for i in order]


def _assert_same(got, expected):
    assert [m.id for m in got] == [e[0] for e in expected]
    np.testing.assert_allclose([m.stamp for m in got], [e[1] for e in expected])
    np.testing.assert_allclose([m.similarity for m in got], [e[2] for e in expected], atol=1e-5)


@pytest.fixture()
def data():
    rng = np.random.default_rng(11)
    n = 400
    db = rng.standard_normal((n, DIM)) * rng.uniform(0.5, 3.0, (n, 1))  # unnormalised on purpose
    ids = np.arange(1000, 1000 + n, dtype=np.uint64)
    stamps = np.arange(n) * 0.1  # 10 Hz
    queries = rng.standard_normal((5, DIM))
    return db, ids, stamps, queries


def _filled(data, exact=True, **kw):
    db, ids, stamps, _ = data
    index = DescriptorIndex(DIM, exact=exact, **kw)
    # in three chunks, including a single scalar entry, to exercise growth
    index.add(ids[:150], db[:150], stamps[:150])
    index.add(int(ids[150]), db[150], float(stamps[150]))
    index.add(ids[151:], db[151:], stamps[151:])
    return index


def test_topk_equals_numpy_bruteforce(data):
    db, ids, stamps, queries = data
    index = _filled(data)
    assert len(index) == len(db)
    for q in queries:
        got = index.query(q, k=7)
        assert all(isinstance(m, Match) for m in got)
        _assert_same(got, _brute(db, ids, stamps, q, 7))
    # k larger than the index returns everything, best first
    assert len(index.query(queries[0], k=10_000)) == len(db)


def test_min_similarity(data):
    db, ids, stamps, queries = data
    index = _filled(data)
    full = _brute(db, ids, stamps, queries[0], 50)
    threshold = full[10][2] - 1e-4  # the 11 best are at or above
    got = index.query(queries[0], k=50, min_similarity=threshold)
    _assert_same(got, [e for e in full if e[2] >= threshold])
    assert len(got) == 11


def test_exclude_recent_by_count_does_not_starve(data):
    db, ids, stamps, _ = data
    index = _filled(data)
    q = db[-1]  # the newest frame itself: trivially its own best match
    assert index.query(q, k=1)[0].id == int(ids[-1])
    eligible = np.arange(len(db)) < len(db) - 30
    got = index.query(q, k=5, exclude_recent_n=30)
    assert len(got) == 5
    _assert_same(got, _brute(db, ids, stamps, q, 5, eligible))
    assert index.query(q, k=5, exclude_recent_n=len(db)) == []
    assert len(index.query(q, k=5, exclude_recent_n=len(db) - 2)) == 2


def test_exclude_recent_by_time(data):
    db, ids, stamps, _ = data
    index = _filled(data)
    q = db[-1]
    # now = newest stamp 39.9 s by default; 5 s window drops stamps >= 34.9 s
    eligible = (stamps[-1] - stamps) > 5.0 + 1e-9
    got = index.query(q, k=6, exclude_recent_s=5.0)
    assert len(got) == 6 and all(m.stamp < 34.9 - 1e-6 for m in got)
    _assert_same(got, _brute(db, ids, stamps, q, 6, eligible))
    # explicit now_stamp in the middle: entries after now are "recent" too
    got = index.query(q, k=6, exclude_recent_s=1.0, now_stamp=10.0)
    _assert_same(got, _brute(db, ids, stamps, q, 6, stamps < 9.0 - 1e-9))
    # both rules together (union of exclusions)
    both = (stamps < 9.0 - 1e-9) & (np.arange(len(db)) < len(db) - 350)
    got = index.query(q, k=100, exclude_recent_s=1.0, now_stamp=10.0, exclude_recent_n=350)
    _assert_same(got, _brute(db, ids, stamps, q, 100, both))
    assert len(got) == 50


def test_exclusion_with_unordered_stamps_uses_scattered_mask(data):
    db, ids, _, _ = data
    rng = np.random.default_rng(5)
    stamps = rng.permutation(len(db)).astype(float)
    index = DescriptorIndex(DIM)
    index.add(ids, db, stamps)
    q = db[3]
    now = stamps[-1]  # default now_stamp: the last added entry's stamp
    eligible = (now - stamps) > 200.0
    got = index.query(q, k=8, exclude_recent_s=200.0)
    _assert_same(got, _brute(db, ids, stamps, q, 8, eligible))


@pytest.mark.parametrize("restrictive", [False, True])
def test_approximate_mode_agrees_and_never_starves(data, restrictive):
    db, ids, stamps, queries = data
    index = _filled(data, exact=False, approx="hnsw", background=False)
    assert index.mode == "hnsw"
    if not restrictive:
        for q in queries:
            got = index.query(q, k=5)
            expected = _brute(db, ids, stamps, q, 5)
            # 400 points with the default HNSW settings: the best match is found
            assert got[0].id == expected[0][0]
            assert len(set(m.id for m in got) & set(e[0] for e in expected)) >= 4
    else:
        # 20 scattered eligible entries among 3000 in a sparse graph: the
        # filtered HNSW search dead-ends (checked on the raw faiss index
        # below); the index must still return all 20 in exact order.
        import faiss

        rng = np.random.default_rng(1)
        big = rng.standard_normal((3000, DIM))
        big_ids = np.arange(3000, dtype=np.uint64)
        st = np.full(3000, 100.0)
        st[rng.choice(3000, 20, replace=False)] = 0.0
        index = DescriptorIndex(DIM, exact=False, approx="hnsw", hnsw_m=4, ef_construction=10, ef_search=8,
                                background=False)
        index.add(big_ids, big, st)
        q = queries[0]
        bits = np.packbits(st == 0.0, bitorder="little")
        params = faiss.SearchParametersHNSW(sel=faiss.IDSelectorBitmap(3000, faiss.swig_ptr(bits)), efSearch=20)
        _, raw = index._approx.search(_unit(q)[None].astype(np.float32), 20, params=params)
        assert (raw >= 0).sum() < 20  # the fallback below is really exercised
        got = index.query(q, k=25, exclude_recent_s=50.0, now_stamp=100.0)
        assert len(got) == 20
        _assert_same(got, _brute(big, big_ids, st, q, 25, st == 0.0))


@pytest.mark.parametrize("exact", [True, False])
def test_state_roundtrip(data, exact, tmp_path):
    db, ids, stamps, queries = data
    kw = {} if exact else {"approx": "hnsw", "background": False}
    index = _filled(data, exact=exact, **kw)
    state = index.state_dict()
    path = tmp_path / "index.pkl"
    path.write_bytes(pickle.dumps(state))
    restored = DescriptorIndex(DIM, exact=exact, **kw)
    assert restored.mode == "exact"  # nothing in it yet
    restored.load_state_dict(pickle.loads(path.read_bytes()))
    assert restored.mode == index.mode == ("exact" if exact else "hnsw")
    assert len(restored) == len(index)
    np.testing.assert_array_equal(restored.ids(), ids)
    np.testing.assert_array_equal(restored.stamps(), stamps)
    np.testing.assert_allclose(restored.descriptors(), index.descriptors(), atol=1e-6)
    before = index.query(queries[1], k=5, exclude_recent_n=3)
    after = restored.query(queries[1], k=5, exclude_recent_n=3)
    if exact:
        assert after == before  # same vectors bit for bit -> identical results
    else:
        _assert_same(after, [(m.id, m.stamp, m.similarity) for m in before])
    with pytest.raises(ValueError, match="dim"):
        DescriptorIndex(DIM + 1).load_state_dict(state)
    with pytest.raises(KeyError, match="ids"):
        DescriptorIndex(DIM).load_state_dict({"dim": DIM})


def test_empty_index_and_empty_add():
    index = DescriptorIndex(4)
    assert index.query(np.ones(4), k=3) == []
    index.add(np.empty(0, dtype=np.uint64), np.empty((0, 4)), np.empty(0))
    assert len(index) == 0 and index.descriptors().shape == (0, 4)


def test_bad_inputs():
    with pytest.raises(ValueError, match="dim"):
        DescriptorIndex(0)
    index = DescriptorIndex(4)
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        index.add([1], np.ones((1, 5)), [0.0])
    with pytest.raises(ValueError, match="NaN"):
        index.add([1], np.array([[1.0, np.nan, 0, 0]]), [0.0])
    with pytest.raises(ValueError, match="zero vector"):
        index.add([1], np.zeros((1, 4)), [0.0])
    with pytest.raises(ValueError, match="stamps must have shape"):
        index.add([1, 2], np.ones((2, 4)), [0.0])
    with pytest.raises(ValueError, match="stamps contain NaN"):
        index.add([1], np.ones((1, 4)), [np.nan])
    with pytest.raises(ValueError, match="non-negative"):
        index.add([-1], np.ones((1, 4)), [0.0])
    with pytest.raises(TypeError, match="ids must be integers"):
        index.add([1.5], np.ones((1, 4)), [0.0])
    with pytest.raises(ValueError, match="duplicates"):
        index.add([3, 3], np.ones((2, 4)), [0.0, 1.0])
    index.add([5, 7], np.eye(4)[:2], [0.0, 1.0])
    with pytest.raises(ValueError, match="id 5 is already"):
        index.add([6, 5], np.eye(4)[2:], [2.0, 3.0])
    assert len(index) == 2  # the failed add added nothing
    with pytest.raises(ValueError, match="k must"):
        index.query(np.ones(4), k=0)
    with pytest.raises(ValueError, match="exclude_recent_n"):
        index.query(np.ones(4), exclude_recent_n=-1)
    with pytest.raises(ValueError, match="exclude_recent_s"):
        index.query(np.ones(4), exclude_recent_s=float("nan"))
    with pytest.raises(ValueError, match="now_stamp"):
        index.query(np.ones(4), exclude_recent_s=1.0, now_stamp=float("inf"))
    with pytest.raises(ValueError, match="descriptor"):
        index.query(np.ones(3))
    strict = DescriptorIndex(4, normalize=False)
    with pytest.raises(ValueError, match="norm 2"):
        strict.add([1], np.array([[2.0, 0, 0, 0]]), [0.0])
    strict.add([1], np.array([[1.0, 0, 0, 0]]), [0.0])
    assert strict.query(np.array([1.0, 0, 0, 0]))[0] == Match(1, 0.0, pytest.approx(1.0))
