"""The retrieval pair: database and query model installed together; stale while descriptors lag the query model."""

from __future__ import annotations

import numpy as np
import torch

from airloop_ros.pipeline.records import Snapshot
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.storage.database import KeyframeDatabase


def db_with(n, version):
    db = KeyframeDatabase(4, keep_thumbnails=False)
    for i in range(n):
        db.add(i, (i + 1) * 10**9, "e", None, "cam", np.eye(4)[i % 4], version, None)
    db.version = version
    return db


def test_install_replaces_the_pair_and_marks_an_older_database_stale():
    s3 = Snapshot(3, torch.nn.Linear(1, 1))
    r = RetrievalState(db_with(0, 0), s3, reembed=True)
    assert r.stale is False  # empty: nothing to recompute
    old = db_with(2, 1)
    r.install(old, s3)
    assert r.db is old and r.query is s3 and r.stale is True
    r.install(db_with(2, 3), s3)
    assert r.stale is False
    assert r.view() == {"database_size": 2, "database_version": 3, "thumbnail_bytes": 0, "query_model_version": 3,
                        "database_behind": 0, "database_max_age": 0}
    mixed = db_with(2, 1)
    mixed.update_descriptors([1], np.eye(4)[2][None], 3)  # one keyframe caught up with the query model
    r.install(mixed, s3)
    assert r.stale is True and r.view()["database_behind"] == 1 and r.view()["database_max_age"] == 2
    no_reembed = RetrievalState(db_with(2, 1), s3, reembed=False)
    assert no_reembed.stale is False  # nothing would recompute it
