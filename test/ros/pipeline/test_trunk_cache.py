"""The trunk cache: keyframes' frozen-trunk outputs, one database at a time, bounded; and its users.

The worker describes through it (one trunk pass per keyframe, handed on to the
trainer and the cache) and the re-embedder runs only the trained stages on
what it holds: the descriptors must be what the split form gives from the
stored thumbnails, whichever path computed them.
"""

from __future__ import annotations

import copy
import logging
import threading

import numpy as np
import pytest
import torch

from airloop_core.model.embed import embed_trunk_features, trunk_features
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.pose_history import PoseHistory
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.records import Frame, Snapshot
from airloop_ros.pipeline.reembedder import Reembedder
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.pipeline.trunk_cache import TrunkCache
from airloop_ros.pipeline.worker import Worker
from airloop_ros.settings import NodeConfig, validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.testing import TINY
from airloop_ros.testing.synthetic import circle_route, place_image
from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot

P = validate(TINY | {"model.freeze_stages": 2, "training.store": "features", "reembed.batch_size": 3,
                     "reembed.min_version_delta": 2})


def snapshots():
    s0 = make_snapshot(learner_from_params(P))
    model = copy.deepcopy(s0.model)
    with torch.no_grad():  # training moves the trainable stages only
        for name, t in model.named_parameters():
            if t.requires_grad:
                t.add_(0.05 * torch.randn_like(t))
    return s0, Snapshot(5, model)


def test_put_get_per_database_and_the_bound():
    stats = Stats()
    f = np.ones((4, 2, 2), np.float16)  # 32 bytes
    cache = TrunkCache(3 * f.nbytes, stats)
    a, b = object(), object()
    assert cache.put(a, 1, f) and cache.put(a, 2, f * 2) and cache.put(a, 3, f * 3)
    assert not cache.put(a, 4, f)  # full: not kept, counted
    assert cache.put(a, 2, f * 5)  # replacing an entry needs no room
    got = cache.get(a, [3, 2, 4, 1])
    assert sorted(got) == [1, 2, 3] and (got[2] == 5).all()
    assert stats.counts()["trunk_cache_full"] == 1 and stats.get("trunk_cache_bytes") == 3 * f.nbytes
    assert cache.get(b, [1, 2]) == {} and len(cache) == 3  # another database finds nothing, empties nothing
    assert cache.put(b, 1, f) and len(cache) == 1 and cache.get(a, [1]) == {}  # a put for another one does
    assert cache.nbytes == f.nbytes and stats.get("trunk_cache_bytes") == f.nbytes
    kept = np.zeros((4, 2, 2), np.float32)
    cache.put(b, 9, kept)
    kept[:] = 7  # the cache holds a float16 copy
    assert cache.get(b, [9])[9].dtype == np.float16 and not cache.get(b, [9])[9].any()


def test_zero_bytes_caches_nothing_and_bad_bounds_are_named():
    stats = Stats()
    off = TrunkCache(0, stats)
    assert not off.put(object(), 1, np.zeros((1, 1, 1), np.float16)) and len(off) == 0
    assert "trunk_cache_full" not in stats.counts()
    for bad in (-1, 1.5, True, "8"):
        with pytest.raises(ValueError, match="max_bytes"):
            TrunkCache(bad, stats)


def test_worker_describes_once_and_hands_the_trunk_output_on():
    s0, _ = snapshots()
    db = KeyframeDatabase(P["model.dim"], True, 90, keep_thumbnails=True)
    r = RetrievalState(db, s0, True)
    stats, pushes, history = Stats(), DropOldestQueue(64), PoseHistory(1000, 0.1, 5.0, 1e-3, 0.0)
    cache = TrunkCache(2**20, stats)
    c = NodeConfig.from_params(P | {"training.enabled": True})
    worker = Worker(c.retrieval, c.odom, c.training, c.environment, DropOldestQueue(8), pushes, history,
                    KeyframeSelector(0.5, 15.0, 0.0), r, stats, logging.getLogger("test"),
                    lambda snap, frames: pytest.fail("the split form does not call embed"), lambda: s0,
                    lambda m: None, lambda env: None, lambda: None, lambda reason, detail: stats.drop(reason),
                    threading.Event(), trunk=cache)
    for stamp, pose, k, v in circle_route(3, 2.0, t0_s=10.0):
        history.add(stamp, pose)
        history.add(stamp + 0.001, pose)
        worker.process(Frame(int(stamp * 1e9), "cam", place_image(k, v, (60, 80)), "default", 0.0))
    ids = db.ids()
    assert len(ids) == len(cache) == 6
    seen = db.thumbnails(ids)  # what each keyframe was described from
    feats = trunk_features(s0.model, seen)
    got = cache.get(db, ids)
    # (one frame at a time there, a batch here: float16 rounding may differ by one step)
    np.testing.assert_allclose(np.stack([got[k] for k in ids]).astype(np.float32), feats, rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(db._indexes["default"].descriptors(),
                               embed_trunk_features(s0.model, np.stack([got[k] for k in ids])), atol=1e-5)
    queued = pushes.drain()
    assert [m.id for _, m, _ in queued] == ids
    np.testing.assert_array_equal(np.stack([f for _, _, f in queued]), np.stack([got[k] for k in ids]))  # the trainer's


def test_reembedding_from_the_cache_equals_the_trunk_on_the_thumbnails():
    s0, s5 = snapshots()
    db = KeyframeDatabase(P["model.dim"], True, 90, keep_thumbnails=True)
    stats = Stats()
    cache = TrunkCache(2**20, stats)
    for i in range(7):
        jpeg, seen = db.make_thumbnail(place_image(i, 0, (60, 80)))
        feats, desc = cache.describe(s0, seen[None])
        db.add(i, (i + 1) * 10**9, "default", None, "cam", desc[0], 0, None, jpeg)
        if i % 2 == 0:  # the others as if loaded from a state: no cached output
            cache.put(db, i, feats[0])
    r = RetrievalState(db, s0, True)
    calls = []
    re = Reembedder(P, r, stats, logging.getLogger("test"),
                    lambda snap, frames: calls.append(len(frames)), lambda: s5, threading.Event(), trunk=cache)
    assert re.reembed_now() is True and not calls  # the thumbnail-only path was never taken
    expect = embed_trunk_features(s5.model, trunk_features(s5.model, db.thumbnails(db.ids())))
    np.testing.assert_allclose(db._indexes["default"].descriptors(), expect, atol=1e-5)
    assert stats.counts()["trunk_cache_misses"] == 3 and len(cache) == 7  # the missing ones were filled in
    # a load installs another database: the old entries are not used for it
    other = KeyframeDatabase(P["model.dim"], True, 90, keep_thumbnails=True)
    jpeg, seen = other.make_thumbnail(place_image(50, 1, (60, 80)))
    other.add(0, 10**9, "default", None, "cam", cache.describe(s0, seen[None])[1][0], 0, None, jpeg)
    with r.lock:
        r.db, r.query = other, s0
    assert re.reembed_now(s5) is True
    np.testing.assert_allclose(other._indexes["default"].descriptors(),
                               embed_trunk_features(s5.model, trunk_features(s5.model, seen[None])), atol=1e-5)
    assert stats.counts()["trunk_cache_misses"] == 4 and len(cache) == 1
