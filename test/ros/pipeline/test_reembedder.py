"""The re-embedder: the query model moves, the database follows in bounded slices between queries."""

from __future__ import annotations

import copy
import logging
import threading

import numpy as np
import torch

from airloop_ros.pipeline.candidates import CandidateOutput
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.pose_history import PoseHistory
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.records import Frame, Snapshot, embed_snapshot
from airloop_ros.pipeline.reembedder import Reembedder
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.pipeline.worker import Worker
from airloop_ros.settings import NodeConfig, validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.testing import TINY
from airloop_ros.testing.synthetic import place_image
from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot


class Log:
    def __init__(self):
        self.warnings = []

    def warning(self, msg):
        self.warnings.append(msg)

    def debug(self, msg):
        pass


def snapshots():
    p = validate(TINY | {"reembed.batch_size": 2, "reembed.min_version_delta": 2})
    s0 = make_snapshot(learner_from_params(p))
    model = copy.deepcopy(s0.model)
    with torch.no_grad():
        for t in model.parameters():
            t.add_(0.05 * torch.randn_like(t))
    return p, s0, Snapshot(5, model)


def filled(p, snap, n, thumbnails=True):
    db = KeyframeDatabase(p["model.dim"], True, 90, keep_thumbnails=thumbnails)
    for i in range(n):
        jpeg, seen = db.make_thumbnail(place_image(i, 0, (60, 80)))
        db.add(i, (i + 1) * 10**9, "e" if i % 2 else "f", None, "cam", embed_snapshot(snap, seen[None])[0],
               snap.version, None, jpeg)
    return db


def make(p, db, query, latest, embed=embed_snapshot):
    log = Log()
    r = RetrievalState(db, query, True)
    return Reembedder(p, r, Stats(), log, embed, lambda: latest, threading.Event()), r, log


def test_the_query_model_moves_at_once_and_the_database_follows_slice_by_slice():
    p, s0, s5 = snapshots()  # batch size 2
    db = filled(p, s0, 5)
    re, r, _ = make(p, db, s0, s5)
    assert re.due()
    assert re.step() == 2  # one slice: the query model moved, the two stalest keyframes followed
    assert r.query is s5 and db.versions().tolist() == [5, 5, 0, 0, 0] and db.version == 0
    assert r.stale and re.due() and db.lag(5) == {"behind": 3, "max_age": 5, "mean_age": 3.0}
    assert re.reembed_now() is True
    assert r.query is s5 and db.version == 5 and set(db.versions().tolist()) == {5} and not r.stale
    for key, ids in db.layout().items():  # every row is the new model on the stored thumbnail
        np.testing.assert_allclose(db._indexes[key].descriptors(), embed_snapshot(s5, db.thumbnails(ids)), atol=1e-5)
    c = re.stats.counts()
    assert c["reembeds"] == 1 and c["reembed_slices"] == 3 and c["reembedded_keyframes"] == 5
    assert not re.due()


def test_a_slice_touches_at_most_batch_size_keyframes_the_stalest_first():
    p, s0, s5 = snapshots()
    db = filled(p, s0, 7)
    mid = Snapshot(3, s5.model)
    db.update_descriptors([0, 1, 2], embed_snapshot(mid, db.thumbnails([0, 1, 2])), 3)  # 0-2 at 3, 3-6 at 0
    seen = []

    def embed(snap, frames):
        seen.append(len(frames))
        return embed_snapshot(snap, frames)

    re, r, _ = make(p, db, s0, s5, embed)
    before = {k: db._indexes[k].descriptors().copy() for k in db.layout()}
    assert re.step() == 2 and seen == [2]
    assert db.versions().tolist() == [3, 3, 3, 5, 5, 0, 0]  # version 0 first, in the order they arrived
    changed = sum(int((np.abs(db._indexes[k].descriptors() - d).max(axis=1) > 1e-6).sum()) for k, d in before.items())
    assert changed == 2  # no other row was rebuilt into something else
    while re.step():
        assert max(seen) <= p["reembed.batch_size"]
    assert db.versions().tolist() == [5] * 7 and sum(seen) == 7


def test_retrieval_runs_between_and_during_slices_and_says_which_versions_it_mixed():
    """A query from another thread while a slice embeds (outside the lock) completes, and the worker's
    candidates carry the query's true model version while their matches report their own."""
    p = validate(TINY | {"reembed.batch_size": 3, "reembed.min_version_delta": 1, "retrieval.min_similarity": -1.0,
                         "retrieval.exclude_recent_s": 0.0, "retrieval.exclude_recent_keyframes": 0,
                         "retrieval.max_candidates": 8, "verification.enabled": False,
                         "training.enabled": False})
    s0 = make_snapshot(learner_from_params(p))
    model = copy.deepcopy(s0.model)
    with torch.no_grad():
        for t in model.parameters():
            t.add_(0.05 * torch.randn_like(t))
    s5 = Snapshot(5, model)
    r = RetrievalState(KeyframeDatabase(p["model.dim"], True, 90, keep_thumbnails=True), s0, True)
    newest = [s0]
    got = []
    c = NodeConfig.from_params(p)
    worker = Worker(c.retrieval, c.odom, c.training, c.environment, DropOldestQueue(8), DropOldestQueue(8), PoseHistory(1000, 0.1, 5.0, 1e-3, 0.0),
                    KeyframeSelector(0.5, 15.0, 0.0), r, Stats(), logging.getLogger("test"), embed_snapshot,
                    lambda: newest[0], CandidateOutput(Stats(), got.append), lambda env: None, lambda: None,
                    lambda reason, detail: None, threading.Event())

    def frame(i, place):
        t = 10.0 + i
        worker.history.add(t, np.array([i, 0, 0, 0, 0, 0, 1.0]))
        worker.history.add(t + 0.001, np.array([i, 0, 0, 0, 0, 0, 1.0]))
        worker.process(Frame(int(t * 1e9), "cam", place_image(place, 0, (60, 80)), "default", 0.0))

    for i in range(6):
        frame(i, i)
    queried = []

    def embed(snap, frames):  # runs outside the retrieval lock: another thread can query meanwhile
        def query():
            with r.lock:  # held by the re-embedder during a slice's embedding, this would wait
                queried.append(len(r.db.query(embed_snapshot(r.query, frames[:1])[0], "default", 100.0, 3,
                                              -1.0, 0.0, 0)))
        t = threading.Thread(target=query)
        t.start()
        t.join(timeout=30)
        assert not t.is_alive(), "a query waited for the re-embedder's slice"
        return embed_snapshot(snap, frames)

    re = Reembedder(p, r, Stats(), Log(), embed, lambda: newest[0], threading.Event())
    newest[0] = s5
    assert re.step() == 3 and queried == [3]  # keyframes 0-2 now at version 5, 3-5 still at 0
    got.clear()
    frame(6, 1)  # between slices: a revisit of place 1, described with the query model
    assert r.db.record(6).version == 5
    np.testing.assert_allclose(r.db._indexes["default"].descriptors()[6],
                               embed_snapshot(s5, r.db.thumbnails([6]))[0], atol=1e-5)
    assert got and all(c.model_version == 5 for c in got)  # the query descriptor's true version
    versions = {c.match_id: r.db.record(c.match_id).version for c in got}
    assert set(versions.values()) == {0, 5}  # the pair mixed versions; each match says its own
    while re.step():
        pass
    assert set(r.db.versions().tolist()) == {5}


def test_database_without_thumbnails_keeps_its_query_model():
    p, s0, s5 = snapshots()
    db = filled(p, s0, 3, thumbnails=False)
    before = {k: db._indexes[k].descriptors().copy() for k in db.layout()}
    re, r, log = make(p, db, s0, s5)
    assert re.due()
    assert re.reembed_now() is False
    assert r.query is s0 and db.version == 0  # no mixing of versions: nothing moved
    for k, d in before.items():
        np.testing.assert_array_equal(db._indexes[k].descriptors(), d)
    assert not re.due()  # blocked for this database: the thread does not spin on it
    re.reembed_now()
    assert len(log.warnings) == 1 and re.stats.counts() == {"reembeds_blocked": 1}
    other = filled(p, s0, 2)  # a load installs another database: it is looked at again
    r.install(other, s0)
    assert re.due()


def test_empty_database_takes_the_snapshot_at_once():
    p, s0, s5 = snapshots()
    db = filled(p, s0, 0)
    re, r, _ = make(p, db, s0, s5)
    assert re.reembed_now() is False
    assert r.query is s5 and db.version == 5


def test_a_load_during_the_work_makes_it_stale():
    p, s0, s5 = snapshots()
    db = filled(p, s0, 5)
    other = filled(p, s0, 1)
    calls = []

    def embed(snap, frames):
        calls.append(len(frames))
        if len(calls) == 1:
            holder[1].install(other, s0)  # the trainer loaded a state meanwhile
        return embed_snapshot(snap, frames)

    holder = make(p, db, s0, s5, embed)
    re, r, _ = holder
    assert re.reembed_now() is False
    assert r.db is other and r.query is s0 and db.version == 0 and other.version == 0


def test_each_chunk_waits_while_retrieval_or_verification_is_busy():
    p, s0, s5 = snapshots()
    db = filled(p, s0, 5)  # batch size 2: chunks 2 + 2, then the last one under the lock
    events = []
    busy_answers = iter([True, True, False] * 10)

    def busy():
        b = next(busy_answers)
        events.append("busy" if b else "free")
        return b

    def embed(snap, frames):
        events.append("embed")
        return embed_snapshot(snap, frames)

    log = Log()
    r = RetrievalState(db, s0, True)
    re = Reembedder(p, r, Stats(), log, embed, lambda: s5, threading.Event(), busy=busy)
    assert re.reembed_now() is True and r.query is s5
    # every embed comes right after a "free" answer: no chunk starts while the worker has work
    for i, e in enumerate(events):
        if e == "embed" and events[i - 1] != "embed":
            assert events[i - 1] == "free", events
    assert events.count("busy") >= 2 * events.count("free") - 2


def test_a_stop_while_waiting_for_the_cpu_abandons_the_work():
    p, s0, s5 = snapshots()
    db = filled(p, s0, 5)
    stop = threading.Event()

    def busy():
        stop.set()  # the node shuts down while retrieval is busy
        return True

    r = RetrievalState(db, s0, True)
    re = Reembedder(p, r, Stats(), Log(), embed_snapshot, lambda: s5, stop, busy=busy)
    assert re.reembed_now() is False and r.query is s0 and db.version == 0
