"""DescriptorIndex at scale: exact/approximate switch-over, exclusion, re-rank, edits.

Small thresholds and a small dimension keep this quick; the faiss indexes are
real (trained IVF-PQ / IVF-Flat, built HNSW).
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from airloop_core.index import APPEND_ONLY_KINDS as APPEND_ONLY
from airloop_core.index import APPROX_KINDS, GRAPH_KINDS, DescriptorIndex

DIM = 32
N = 12_000  # above the IVF-PQ training minimum (39 * 256)


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _brute(db, ids, q, k, eligible=None):
    """Independent float64 numpy top-k (ids, cosines) over the eligible rows."""
    s = _unit(db.astype(np.float64)) @ _unit(q.astype(np.float64))
    if eligible is not None:
        s = np.where(eligible, s, -np.inf)
    order = np.argsort(-s, kind="stable")[:k]
    order = order[np.isfinite(s[order])]
    return [int(ids[i]) for i in order], s[order]


@pytest.fixture(scope="module")
def places():
    """Structured descriptors: 1200 places, each seen 10 times with noise."""
    rng = np.random.default_rng(3)
    centres = _unit(rng.standard_normal((N // 10, DIM)))
    which = rng.permutation(np.repeat(np.arange(N // 10), 10))
    db = centres[which] + 0.1 * rng.standard_normal((N, DIM))
    ids = np.arange(5000, 5000 + N, dtype=np.uint64)
    stamps = np.arange(N) * 0.1
    queries = centres[rng.integers(0, len(centres), 20)] + 0.1 * rng.standard_normal((20, DIM))
    return db.astype(np.float32), ids, stamps, queries


def _approx_index(kind, **kw):
    kw.setdefault("approx_threshold", 1000)
    kw.setdefault("retrain_growth", None)
    kw.setdefault("background", False)  # built inside add: tests of the built structure
    if kind in GRAPH_KINDS:  # a sparser graph builds faster; still ample for 12k points
        kw.setdefault("hnsw_m", 8)
        kw.setdefault("ef_construction", 20)
    return DescriptorIndex(DIM, exact=None, approx=kind, **kw)


_BUILT: dict = {}


def _built(kind, places):
    """One read-only index per kind over the places set (IVF-PQ training
    dominates this file's run time); tests that edit build their own."""
    if kind not in _BUILT:
        db, ids, stamps, _ = places
        index = _approx_index(kind)
        index.add(ids, db, stamps)
        _BUILT[kind] = index
    return _BUILT[kind]


def _check_exact_scores(index, q, got, eligible_ids=None):
    """Similarities are the exact cosines of the stored vectors, best first."""
    stored = dict(zip(index.ids().tolist(), index.descriptors()))
    for m in got:
        assert m.similarity == pytest.approx(float(_unit(q.astype(np.float64)) @ stored[m.id]), abs=1e-5)
        if eligible_ids is not None:
            assert m.id in eligible_ids
    sims = [m.similarity for m in got]
    assert sims == sorted(sims, reverse=True)


def test_auto_mode_is_exact_and_identical_below_threshold(places):
    db, ids, stamps, queries = places
    auto = DescriptorIndex(DIM, exact=None, approx="ivf_pq", approx_threshold=N, background=False)
    exact = DescriptorIndex(DIM, exact=True)
    for index in (auto, exact):
        index.add(ids[:5000], db[:5000], stamps[:5000])
        for i in range(5000, 5300):  # one at a time, as the node adds
            index.add(int(ids[i]), db[i], float(stamps[i]))
        index.add(ids[5300 : N - 1], db[5300 : N - 1], stamps[5300 : N - 1])
    assert auto.mode == "exact" and auto.switch_size() == N and len(auto) == N - 1
    for q in queries:
        for kw in ({}, {"exclude_recent_n": 100}, {"exclude_recent_s": 30.0, "now_stamp": 700.0}):
            assert auto.query(q, k=10, **kw) == exact.query(q, k=10, **kw)
    # one more entry crosses the threshold
    auto.add(int(ids[-1]), db[-1], float(stamps[-1]))
    assert auto.mode == "ivf_pq" and len(auto) == N


@pytest.mark.parametrize("kind", APPROX_KINDS)
def test_switch_over_keeps_every_entry(places, kind):
    db, ids, stamps, _ = places
    index = _approx_index(kind, approx_threshold=3000)
    index.add(ids[:2000], db[:2000], stamps[:2000])
    assert index.mode == "exact"
    for i in range(2000, 2100):
        index.add(int(ids[i]), db[i], float(stamps[i]))
    index.add(ids[2100:], db[2100:], stamps[2100:])  # crosses the threshold
    expected_switch = 39 * 256 if kind == "ivf_pq" else 3000  # PQ needs its training set
    assert index.switch_size() == expected_switch
    assert index.mode == kind
    assert len(index) == N and index._approx.ntotal == N
    np.testing.assert_array_equal(index.ids(), ids)
    np.testing.assert_array_equal(index.stamps(), stamps)
    np.testing.assert_allclose(index.descriptors(), _unit(db), atol=1e-6)
    # every entry is in the approximate index exactly once: a sample of
    # entries each finds itself first, with similarity 1
    rng = np.random.default_rng(0)
    for i in rng.choice(N, 300, replace=False):
        top = index.query(db[i], k=1)
        assert top[0].id == int(ids[i]) and top[0].similarity == pytest.approx(1.0, abs=1e-5)


def test_ivf_retrains_as_it_grows_without_losing_entries(places):
    db, ids, stamps, _ = places
    index = DescriptorIndex(DIM, exact=False, approx="ivf_flat", retrain_growth=2.0, background=False)
    index.add(ids[:1000], db[:1000], stamps[:1000])  # 39 * 16 = 624 needed for 16 cells
    assert index.mode == "ivf_flat" and index._approx.nlist == 16
    index.add(ids[1000:1999], db[1000:1999], stamps[1000:1999])
    assert index._built_at == 1000  # not yet grown twofold
    index.add(ids[1999:], db[1999:], stamps[1999:])
    assert index._built_at == N and index._approx.nlist == 128 and index._approx.ntotal == N
    np.testing.assert_array_equal(index.ids(), ids)
    for i in (0, 999, 1999, N - 1):
        assert index.query(db[i], k=1)[0].id == int(ids[i])


def test_below_training_size_stays_exact():
    rng = np.random.default_rng(8)
    db = rng.standard_normal((700, DIM))
    ids = np.arange(700, dtype=np.uint64)
    index = DescriptorIndex(DIM, exact=False, approx="ivf_flat", nlist=16, background=False)
    reference = DescriptorIndex(DIM)
    assert index.min_train_size() == 39 * 16 and index.switch_size() == 624
    index.add(ids[:623], db[:623], np.zeros(623))
    reference.add(ids[:623], db[:623], np.zeros(623))
    assert index.mode == "exact"  # too few vectors to train 16 cells: exact, not an error
    assert index.query(db[5], k=8) == reference.query(db[5], k=8)
    index.add(ids[623:], db[623:], np.zeros(77))
    assert index.mode == "ivf_flat" and index._approx.ntotal == 700
    assert DescriptorIndex(DIM, exact=False, approx="ivf_pq").min_train_size() == 39 * 256  # PQ codebooks
    # removing back below the training size drops to exact search
    index.remove(ids[:100])
    assert index.mode == "exact" and len(index) == 600
    got, _ = _brute(db[100:], ids[100:], db[200], 8)
    assert [m.id for m in index.query(db[200], k=8)] == got


@pytest.mark.parametrize("kind", ["ivf_pq", "hnsw_sq"])
def test_reranked_scores_are_exact_cosines(places, kind):
    db, ids, stamps, queries = places
    index = _built(kind, places)
    assert index.mode == kind
    hits = 0
    for q in queries:
        got = index.query(q, k=10)
        assert len(got) == 10
        _check_exact_scores(index, q, got)
        best, _ = _brute(db, ids, q, 10)
        hits += len(set(m.id for m in got) & set(best))
    # structured data (a place seen 10 times): the approximate top-10 is
    # nearly the exact one
    assert hits / (10 * len(queries)) >= 0.9


@pytest.mark.parametrize("kind", APPROX_KINDS)
def test_exclusion_in_approximate_mode(places, kind):
    db, ids, stamps, queries = places
    index = _built(kind, places)
    assert index.mode == kind
    pos = np.arange(N)
    for q in list(queries[:5]) + [db[-1], db[-50]]:  # newest frames: their own neighbours are recent
        for kw, eligible in (
            ({"exclude_recent_n": 300}, pos < N - 300),
            ({"exclude_recent_s": 40.0}, (stamps[-1] - stamps) > 40.0),
            ({"exclude_recent_s": 5.0, "now_stamp": 600.0}, (600.0 - stamps) > 5.0),
            ({"exclude_recent_n": N - 50}, pos < 50),  # only 50 left: still 10 returned
        ):
            got = index.query(q, k=10, **kw)
            assert len(got) == 10
            _check_exact_scores(index, q, got, set(ids[eligible].tolist()))


@pytest.mark.parametrize("kind", APPROX_KINDS)
def test_scattered_exclusion_never_starves(places, kind):
    db, ids, _, queries = places
    rng = np.random.default_rng(4)
    stamps = np.full(N, 100.0)
    few = rng.choice(N, 15, replace=False)
    stamps[few] = 0.0  # 15 old entries scattered over every cell, the rest recent
    index = _approx_index(kind)
    index.add(ids, db, stamps)
    eligible = stamps == 0.0
    for q in queries[:3]:
        got = index.query(q, k=25, exclude_recent_s=50.0, now_stamp=100.0)
        expected, sims = _brute(db, ids, q, 25, eligible)
        assert [m.id for m in got] == expected  # all 15, in exact order
        np.testing.assert_allclose([m.similarity for m in got], sims, atol=1e-5)
    # unordered stamps (bitmap selector), with enough eligible entries
    stamps = rng.permutation(N).astype(float)
    index = _approx_index(kind)
    index.add(ids, db, stamps)
    eligible_ids = set(ids[(N - stamps) > 3000.0].tolist())
    for q in queries[:3]:
        got = index.query(q, k=10, exclude_recent_s=3000.0, now_stamp=float(N))
        assert len(got) == 10
        _check_exact_scores(index, q, got, eligible_ids)


@pytest.mark.parametrize("kind", APPROX_KINDS)
def test_remove_and_update_in_approximate_mode(places, kind):
    db, ids, stamps, _ = places
    index = _approx_index(kind, rebuild_fraction=0.5)  # no rebuild: the edited structure is under test
    index.add(ids, db, stamps)
    rng = np.random.default_rng(6)
    gone = rng.choice(N, 400, replace=False)
    index.remove(ids[gone])
    assert index.mode == kind and len(index) == N - 400
    keep = np.setdiff1d(np.arange(N), gone)
    np.testing.assert_array_equal(index.ids(), ids[keep])
    np.testing.assert_array_equal(index.stamps(), stamps[keep])
    if kind in APPEND_ONLY:  # the structure keeps them, filtered out of answers
        assert index._approx.ntotal == N and index._struct.dead == 400
    else:
        assert index._approx.ntotal == N - 400
    gone_ids = set(ids[gone].tolist())
    for i in gone[:40]:
        got = index.query(db[i], k=10)
        assert len(got) == 10 and not gone_ids & {m.id for m in got}
    for i in keep[::200]:  # positions shifted: each still finds itself
        assert index.query(db[i], k=1)[0].id == int(ids[i])
    # time exclusion after a remove (range selector over shifted slots)
    got = index.query(db[keep[-1]], k=10, exclude_recent_n=100)
    _check_exact_scores(index, db[keep[-1]], got, set(ids[keep[:-100]].tolist()))
    # re-embedded slice: new vectors found, old ones no longer
    slice_ids = ids[keep[:50]]
    new = rng.standard_normal((50, DIM)).astype(np.float32)
    index.update_descriptors(slice_ids, new)
    assert len(index) == N - 400
    if kind in APPEND_ONLY:  # the slice is scored exactly beside the structure (the delta set)
        assert index.delta_size == 50
    else:
        assert index._approx.ntotal == N - 400
    for j in range(0, 50, 5):
        top = index.query(new[j], k=1)[0]
        assert top.id == int(slice_ids[j]) and top.similarity == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(index.descriptors()[:50], _unit(new), atol=1e-6)
    # adding after a remove keeps the id -> vector pairing
    index.add([10**9], db[gone[0]], [stamps[-1] + 1])
    assert index.query(db[gone[0]], k=1)[0].id == 10**9


def test_state_roundtrip_auto_mode(places, tmp_path):
    db, ids, stamps, queries = places
    index = _built("ivf_pq", places)
    path = tmp_path / "index.pkl"
    path.write_bytes(pickle.dumps(index.state_dict()))
    restored = _approx_index("ivf_pq")
    restored.load_state_dict(pickle.loads(path.read_bytes()))
    assert restored.mode == "ivf_pq" and len(restored) == N and restored._approx.ntotal == N
    np.testing.assert_array_equal(restored.ids(), ids)
    np.testing.assert_array_equal(restored.descriptors(), index.descriptors())
    for q in queries[:5]:
        # same vectors, same deterministic training: the same answers
        assert restored.query(q, k=10, exclude_recent_n=5) == index.query(q, k=10, exclude_recent_n=5)
    # this index's own mode wins: an exact index loads the same state exactly
    plain = DescriptorIndex(DIM)
    plain.load_state_dict(index.state_dict())
    assert plain.mode == "exact" and len(plain) == N


def test_bad_inputs_approximate(places):
    db, ids, stamps, _ = places
    with pytest.raises(ValueError, match="approx must be one of"):
        DescriptorIndex(DIM, approx="lsh")
    with pytest.raises(ValueError, match="pq_m must divide"):
        DescriptorIndex(DIM, pq_m=5)
    with pytest.raises(ValueError, match="retrain_growth"):
        DescriptorIndex(DIM, retrain_growth=1.0)
    with pytest.raises(ValueError, match="exact must be"):
        DescriptorIndex(DIM, exact="auto")
    with pytest.raises(ValueError, match="approx_threshold"):
        DescriptorIndex(DIM, exact=None, approx_threshold=0)
    with pytest.raises(ValueError, match="nprobe"):
        DescriptorIndex(DIM, nprobe=-2)
    index = _approx_index("ivf_flat")
    index.add(ids[:2000], db[:2000], stamps[:2000])
    assert index.mode == "ivf_flat"
    before = index.descriptors()
    bad = db[2000:2010].copy()
    bad[4, 1] = np.inf
    with pytest.raises(ValueError, match="row 4"):
        index.add(ids[2000:2010], bad, stamps[2000:2010])
    with pytest.raises(ValueError, match="id 5003 is already"):
        index.add([99_999, 5003], db[:2], [1.0, 2.0])
    with pytest.raises(KeyError, match="id 1 is not in the index"):
        index.remove([5000, 1])
    with pytest.raises(ValueError, match="duplicates"):
        index.remove([5000, 5000])
    with pytest.raises(ValueError, match="rows"):
        index.update_descriptors([5000, 5001], db[:1])
    with pytest.raises(KeyError, match="not in the index"):
        index.update_descriptors([12], db[:1])
    with pytest.raises(ValueError, match="zero vector"):
        index.update_descriptors([5000], np.zeros((1, DIM)))
    # none of the failed calls changed anything
    assert len(index) == 2000 and index._approx.ntotal == 2000
    np.testing.assert_array_equal(index.descriptors(), before)
    np.testing.assert_array_equal(index.ids(), ids[:2000])
    with pytest.raises(ValueError, match="k must"):
        index.query(db[0], k=0)
    with pytest.raises(ValueError, match="exclude_recent_s"):
        index.query(db[0], exclude_recent_s=-1.0)


def test_faiss_fast_scan_still_loses_entries_added_after_a_removal():
    """Why ``ivf_fastscan`` is append-only in DescriptorIndex: in faiss 1.16.1 vectors added to an
    IVF fast-scan index after a ``remove_ids`` are often not found again, though a fresh index
    holding the same vectors finds every one. When this fails, faiss fixed it: the kind can
    then edit in place like ``ivf_flat``."""
    import faiss

    rng = np.random.default_rng(0)
    centres = rng.standard_normal((1200, DIM))
    x = _unit(centres[rng.integers(0, 1200, N)] + 0.1 * rng.standard_normal((N, DIM))).astype(np.float32)
    new = _unit(rng.standard_normal((50, DIM))).astype(np.float32)

    def found(index, vecs, ids):
        _, got = index.search(vecs, 100)
        return int(sum(i in row for i, row in zip(ids, got)))

    def fresh(vecs):
        index = faiss.IndexIVFPQFastScan(faiss.IndexFlatL2(DIM), DIM, 64, DIM // 4, 4)
        index.train(x)
        index.add_with_ids(vecs, np.arange(len(vecs), dtype=np.int64))
        index.nprobe = 64  # every cell: only the codes decide
        return index

    both = x.copy()
    both[:50] = new
    assert found(fresh(both), new, range(50)) == 50
    edited = fresh(x)
    edited.remove_ids(np.arange(50, dtype=np.int64))
    edited.add_with_ids(new, np.arange(50, dtype=np.int64))
    assert found(edited, new, range(50)) < 50


def test_per_kind_defaults_follow_their_costs():
    """Fast-scan probes a quarter of its cells and rebuilds at 1 % stale (seconds to rebuild);
    graphs rebuild at 5 %; IVF-PQ / IVF-flat probe 32 cells; an explicit setting wins."""
    fast = DescriptorIndex(DIM, exact=False)
    assert fast.approx == "ivf_fastscan" and fast.rebuild_fraction == 0.01
    assert fast.nprobe_for(1024) == 256 and fast.nprobe_for(16) == 4 and fast.nprobe_for(1) == 1
    assert DescriptorIndex(DIM, approx="hnsw_sq").rebuild_fraction == 0.05
    assert DescriptorIndex(DIM, approx="ivf_pq").nprobe_for(1024) == 32
    assert DescriptorIndex(DIM, approx="ivf_pq").nprobe_for(8) == 8
    assert DescriptorIndex(DIM, nprobe=7, rebuild_fraction=0.2).nprobe_for(1024) == 7
    assert DescriptorIndex(DIM, nprobe=7, rebuild_fraction=0.2).rebuild_fraction == 0.2
