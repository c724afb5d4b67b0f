"""The re-embedder: descriptors and query model swap together, or not at all."""

from __future__ import annotations

import copy
import threading

import numpy as np
import torch

from airloop_ros.database import KeyframeDatabase
from airloop_ros.params import validate
from airloop_ros.records import Snapshot, embed_snapshot
from airloop_ros.reembedder import Reembedder
from airloop_ros.retrieval import RetrievalState
from airloop_ros.stats import Stats
from airloop_ros.testing.synthetic import place_image
from airloop_ros.testing import TINY
from airloop_ros.trainer import learner_from_params, make_snapshot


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


def test_whole_database_and_query_model_move_to_the_new_snapshot_together():
    p, s0, s5 = snapshots()
    db = filled(p, s0, 5)
    re, r, _ = make(p, db, s0, s5)
    assert re.due()
    assert re.reembed_now() is True
    assert r.query is s5 and db.version == 5 and set(db.versions().tolist()) == {5}
    for key, ids in db.layout().items():  # every row is the new model on the stored thumbnail
        np.testing.assert_allclose(db._indexes[key].descriptors(), embed_snapshot(s5, db.thumbnails(ids)), atol=1e-5)
    assert re.stats.counts()["reembeds"] == 1 and re.stats.get("last_reembed_keyframes") == 5
    assert not re.due()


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
