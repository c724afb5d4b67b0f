"""DescriptorIndex background build: exact answers while building, no edit lost, swap, delta set.

The builder thread is held at a gate (its first faiss add) so that queries and
edits really happen while a build is in flight; waits are on conditions with
deadlines, never sleeps.
"""

from __future__ import annotations

import threading
import weakref

import numpy as np
import pytest

import airloop_core.index.background_build as build_mod
import airloop_core.index.structure as structure_mod
from airloop_core.index import DescriptorIndex

DIM = 32
N = 2400
DEADLINE = 60.0
KINDS = ("ivf_fastscan", "hnsw_sq", "ivf_flat")  # the default, a graph (both: delta set), an in-place IVF


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def places():
    """240 places seen 10 times each, plus fresh views as queries."""
    rng = np.random.default_rng(5)
    centres = _unit(rng.standard_normal((N // 10, DIM)))
    which = rng.permutation(np.repeat(np.arange(N // 10), 10))
    db = (centres[which] + 0.1 * rng.standard_normal((N, DIM))).astype(np.float32)
    ids = np.arange(100, 100 + N, dtype=np.uint64)
    stamps = np.arange(N) * 0.1
    queries = (centres[rng.integers(0, len(centres), 12)] + 0.1 * rng.standard_normal((12, DIM))).astype(np.float32)
    return db, ids, stamps, queries


def _brute(index, q, k, eligible=None):
    """Independent float64 top-k over the index's own stored entries."""
    db = index.descriptors().astype(np.float64)
    s = db @ _unit(q.astype(np.float64))
    if eligible is not None:
        s = np.where(eligible, s, -np.inf)
    order = np.argsort(-s, kind="stable")[:k]
    order = order[np.isfinite(s[order])]
    return [int(i) for i in index.ids()[order]], s[order]


def _assert_exact(index, q, k, **kw):
    """The answer equals the brute-force top-k under the same exclusion."""
    ids = index.ids()
    stamps = index.stamps()
    eligible = np.ones(len(ids), dtype=bool)
    if "exclude_recent_n" in kw:
        eligible[len(ids) - kw["exclude_recent_n"] :] = False
    if "exclude_recent_s" in kw:
        now = kw.get("now_stamp", stamps[-1])
        eligible &= (now - stamps) > kw["exclude_recent_s"]
    got = index.query(q, k=k, **kw)
    want, sims = _brute(index, q, k, eligible)
    assert [m.id for m in got] == want
    np.testing.assert_allclose([m.similarity for m in got], sims, atol=1e-5)


def _assert_sound(index, q, k, **kw):
    """Approximate answer: eligible, exact cosines, best first, nearly the exact top-k."""
    ids = index.ids()
    stamps = index.stamps()
    stored = dict(zip(ids.tolist(), index.descriptors().astype(np.float64)))
    eligible = np.ones(len(ids), dtype=bool)
    if "exclude_recent_n" in kw:
        eligible[len(ids) - kw["exclude_recent_n"] :] = False
    if "exclude_recent_s" in kw:
        eligible &= (kw.get("now_stamp", stamps[-1]) - stamps) > kw["exclude_recent_s"]
    ok = set(ids[eligible].tolist())
    got = index.query(q, k=k, **kw)
    assert len(got) == min(k, len(ok))
    assert len({m.id for m in got}) == len(got)  # an entry is never returned twice
    qn = _unit(q.astype(np.float64))
    for m in got:
        assert m.id in ok
        assert m.similarity == pytest.approx(float(stored[m.id] @ qn), abs=1e-5)
    sims = [m.similarity for m in got]
    assert sims == sorted(sims, reverse=True)
    want, _ = _brute(index, q, k, eligible)
    return len({m.id for m in got} & set(want)) / len(want)


class Gate:
    """Holds the builder thread at its first faiss add until opened."""

    def __init__(self, monkeypatch):
        self.entered = threading.Event()
        self.open = threading.Event()
        orig = structure_mod.Structure.add

        def gated(st, vec, slots):
            if threading.current_thread().name == "descriptor-index-build":
                self.entered.set()
                assert self.open.wait(DEADLINE), "gate never opened"
            return orig(st, vec, slots)

        monkeypatch.setattr(structure_mod.Structure, "add", gated)
        # small chunks and tail: the gate stops the build after its first chunk,
        # and the entries added meanwhile need a catch-up round
        monkeypatch.setattr(build_mod, "_BUILD_CHUNK", 256)
        monkeypatch.setattr(build_mod, "_SWAP_TAIL", 16)


def _index(kind, **kw):
    kw.setdefault("approx_threshold", 1000)
    kw.setdefault("retrain_growth", None)
    kw.setdefault("hnsw_m", 8)
    kw.setdefault("ef_construction", 20)
    return DescriptorIndex(DIM, exact=None, approx=kind, **kw)


@pytest.mark.parametrize("kind", KINDS)
def test_build_in_background_loses_nothing(places, kind, monkeypatch):
    db, ids, stamps, queries = places
    gate = Gate(monkeypatch)
    index = _index(kind)
    index.add(ids[:1200], db[:1200], stamps[:1200])  # crosses the threshold: the build starts
    assert gate.entered.wait(DEADLINE)
    assert index.building and index.mode == "exact"
    # while the builder holds its first chunk (slots 0..255): edits of every kind
    index.add(ids[1200:1500], db[1200:1500], stamps[1200:1500])  # more than the swap tail: a catch-up round
    for i in range(1500, 1520):  # one at a time, as the node adds
        index.add(int(ids[i]), db[i], float(stamps[i]))
    rng = np.random.default_rng(1)
    early = ids[[10, 11, 200]]  # copied before the edit: the structure holds the old vectors
    late = ids[[900, 901]]  # copied after the edit: the structure holds the new vectors
    new_early = rng.standard_normal((3, DIM)).astype(np.float32)
    new_late = rng.standard_normal((2, DIM)).astype(np.float32)
    index.update_descriptors(early, new_early)
    index.update_descriptors(late, new_late)
    gone = ids[[5, 600, 1300]]
    index.remove(gone)
    # queries during the build are exact, exclusion included
    assert index.mode == "exact"
    for q in queries[:4]:
        _assert_exact(index, q, 10)
        _assert_exact(index, q, 10, exclude_recent_n=400)
        _assert_exact(index, q, 10, exclude_recent_s=30.0)
    # bad input during the build is refused and changes nothing
    with pytest.raises(ValueError, match="already in the index"):
        index.add([int(ids[0])], db[0], [999.0])
    bad = db[1520:1522].copy()
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="row 1"):
        index.add(ids[1520:1522], bad, stamps[1520:1522])
    with pytest.raises(KeyError, match="not in the index"):
        index.update_descriptors([int(gone[0])], db[:1])
    assert len(index) == 1520 - 3

    gate.open.set()
    assert index.wait_built(DEADLINE)
    assert index.mode == kind and index.builds == 1 and index.build_error is None
    assert index.last_build["background"] and index.last_build["n"] == 1200
    assert index.last_build["n_at_swap"] == 1517
    expected_ids = np.setdiff1d(ids[:1520], gone)
    np.testing.assert_array_equal(index.ids(), expected_ids)
    if kind == "ivf_flat":
        assert index._approx.ntotal == 1517 and index.delta_size == 0
    else:
        # an append-only structure keeps what it copied: one entry removed after its copy
        # (filtered out of answers), the three vectors changed after their copy
        # scored exactly
        assert index._approx.ntotal == 1518 and index._struct.dead == 1
        assert index.delta_size == 3
        np.testing.assert_array_equal(np.sort(index._stale), [10, 11, 200])
    # every entry, however it arrived, finds itself with its current vector
    current = dict(zip(index.ids().tolist(), index.descriptors()))
    for kid in [*early.tolist(), *late.tolist(), *ids[[0, 700, 1199, 1200, 1499, 1519]].tolist()]:
        top = index.query(current[kid], k=1)[0]
        assert top.id == kid and top.similarity == pytest.approx(1.0, abs=1e-5)
    gone_set = set(gone.tolist())
    for i in (5, 600, 1300):  # a removed entry's own vector: never returned
        assert not gone_set & {m.id for m in index.query(db[i], k=10)}
    # the old vectors of updated entries no longer score as themselves
    for j, i in enumerate((10, 11, 200)):
        hit = [m for m in index.query(db[i], k=20) if m.id == int(ids[i])]
        assert not hit or hit[0].similarity == pytest.approx(float(_unit(new_early[j]) @ _unit(db[i])), abs=1e-5)
    overlap = [
        _assert_sound(index, q, 10, **kw)
        for q in queries
        for kw in ({}, {"exclude_recent_n": 400}, {"exclude_recent_s": 30.0})
    ]
    assert np.mean(overlap) >= 0.9
    # the node's pattern after the swap: single adds go straight into the structure
    before = index._approx.ntotal
    index.add(int(ids[1520]), db[1520], float(stamps[1520]))
    assert index._approx.ntotal == before + 1
    assert index.query(db[1520], k=1)[0].id == int(ids[1520])
    index.close()


@pytest.mark.parametrize("kind", ["hnsw_sq", "ivf_fastscan"])
def test_append_only_delta_set_and_rebuild(places, kind):
    db, ids, stamps, queries = places
    index = _index(kind, rebuild_fraction=0.1)
    index.add(ids, db, stamps)
    assert index.wait_built(DEADLINE) and index.mode == kind and index.builds == 1
    rng = np.random.default_rng(2)
    # a re-embedded slice below the rebuild fraction: scored exactly beside the graph
    part = rng.choice(N, 200, replace=False)
    new = (db[part] + 0.02 * rng.standard_normal((200, DIM))).astype(np.float32)
    index.update_descriptors(ids[part], new)
    assert index.delta_size == 200 and not index.building
    for j in range(0, 200, 20):
        # the graph still holds the entry's old vector nearby: one answer per entry
        _assert_sound(index, new[j], 5)
        top = index.query(new[j], k=1)[0]
        assert top.id == int(ids[part[j]]) and top.similarity == pytest.approx(1.0, abs=1e-5)
    for q in queries[:4]:
        assert _assert_sound(index, q, 10, exclude_recent_n=100) >= 0.8
    gone = ids[rng.choice(np.setdiff1d(np.arange(N), part), 20, replace=False)]
    index.remove(gone)
    for q in queries:
        assert not set(gone.tolist()) & {m.id for m in index.query(q, k=10)}
    # more than a tenth of the index stale + removed: a background rebuild
    more = np.setdiff1d(np.arange(N), part)[:100]
    more = more[~np.isin(ids[more], gone)]
    index.update_descriptors(ids[more], db[more] * 1.0)
    assert index.wait_built(DEADLINE)
    assert index.builds == 2 and index.delta_size == 0
    assert index._approx.ntotal == N - 20  # rebuilt from the entries present, current vectors
    for j in range(0, 200, 25):
        assert index.query(new[j], k=1)[0].id == int(ids[part[j]])
    index.close()


def test_state_dict_during_build_is_consistent(places, monkeypatch):
    db, ids, stamps, queries = places
    gate = Gate(monkeypatch)
    index = _index("hnsw_sq")
    index.add(ids[:1500], db[:1500], stamps[:1500])
    assert gate.entered.wait(DEADLINE)
    index.add(ids[1500:1600], db[1500:1600], stamps[1500:1600])
    index.update_descriptors(ids[:2], db[2000:2002])
    state = index.state_dict()  # taken mid-build: the entries as they are now
    np.testing.assert_array_equal(state["ids"], ids[:1600])
    np.testing.assert_allclose(state["descriptors"][:2], _unit(db[2000:2002]), atol=1e-6)
    np.testing.assert_allclose(state["descriptors"][2:], _unit(db[2:1600]), atol=1e-6)
    gate.open.set()
    assert index.wait_built(DEADLINE)
    monkeypatch.undo()
    restored = _index("hnsw_sq")
    restored.load_state_dict(state)
    assert restored.wait_built(DEADLINE) and restored.mode == "hnsw_sq" and len(restored) == 1600
    np.testing.assert_array_equal(restored.descriptors(), index.descriptors())
    for q in queries[:4]:
        _assert_sound(restored, q, 10, exclude_recent_s=20.0)
    # loading into an index mid-build abandons that build: the loaded contents win
    index.close()
    restored.close()


def test_close_stops_a_build_and_failures_stay_exact(places, monkeypatch):
    db, ids, stamps, queries = places
    gate = Gate(monkeypatch)
    index = _index("ivf_flat")
    index.add(ids[:1200], db[:1200], stamps[:1200])
    assert gate.entered.wait(DEADLINE)
    thread = index._thread
    assert thread.daemon
    index.close(timeout=0)  # abandons the build; the thread stops at its next check
    gate.open.set()
    thread.join(DEADLINE)
    assert not thread.is_alive()
    assert index.mode == "exact" and index.builds == 0 and not index.building
    index.add(ids[1200:1300], db[1200:1300], stamps[1200:1300])  # a closed index starts no build
    assert not index.building
    _assert_exact(index, queries[0], 10, exclude_recent_n=50)

    # an index its owner drops mid-build: the builder holds it only weakly and stops
    dropped = _index("ivf_flat")
    gate.entered.clear()
    gate.open.clear()
    dropped.add(ids[:1200], db[:1200], stamps[:1200])
    assert gate.entered.wait(DEADLINE)
    thread, ref = dropped._thread, weakref.ref(dropped)
    del dropped
    assert ref() is None
    gate.open.set()
    thread.join(DEADLINE)
    assert not thread.is_alive()

    monkeypatch.undo()

    def broken(st, vec, slots):
        raise MemoryError("no room for the structure")

    monkeypatch.setattr(structure_mod.Structure, "add", broken)
    failing = _index("ivf_flat")
    failing.add(ids[:1200], db[:1200], stamps[:1200])
    assert failing.wait_built(DEADLINE)
    assert failing.mode == "exact" and failing.build_error == "MemoryError: no room for the structure"
    failing.add(ids[1200:1300], db[1200:1300], stamps[1200:1300])
    assert not failing.building  # a failed build is not retried on every add
    _assert_exact(failing, queries[1], 10, exclude_recent_s=5.0)


def test_bad_background_settings():
    with pytest.raises(ValueError, match="background"):
        DescriptorIndex(DIM, background="yes")
    with pytest.raises(ValueError, match="rebuild_fraction"):
        DescriptorIndex(DIM, rebuild_fraction=0.0)
    with pytest.raises(ValueError, match="rebuild_fraction"):
        DescriptorIndex(DIM, rebuild_fraction=True)


def test_edits_that_void_a_build_restart_it(places, monkeypatch):
    db, ids, stamps, queries = places
    gate = Gate(monkeypatch)
    index = _index("hnsw_sq")
    index.add(ids[:1200], db[:1200], stamps[:1200])
    assert gate.entered.wait(DEADLINE)
    first = index._thread
    index.remove(ids[:300])  # below the threshold again: the build is void, search stays exact
    assert not index.building and index.mode == "exact"
    gate.open.set()
    first.join(DEADLINE)
    assert not first.is_alive() and index.builds == 0 and index.mode == "exact"
    _assert_exact(index, queries[0], 10, exclude_recent_n=20)
    index.add(ids[1200:1400], db[1200:1400], stamps[1200:1400])  # crosses again
    assert index.wait_built(DEADLINE) and index.builds == 1 and index.mode == "hnsw_sq"
    index.close()
