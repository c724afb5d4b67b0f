"""The keyframe database and the query model, as one pair under one lock.

With re-embedding on, the query model is the newest snapshot the re-embedder
has taken; the database's descriptors follow it a slice at a time (the
stalest first), so between slices it holds descriptors of several versions,
each keyframe's own version on its record: a query result says which
version each matched descriptor came from, beside the query's version. A
state load installs a loaded database with the loaded model. The worker holds
:attr:`RetrievalState.lock` from embedding a keyframe to adding it, so it
never sees half of a slice.

``lock`` is re-entrant: a load holds it while reading the files and
installing the new pair (the worker waits rather than adding keyframes to a
database that is about to be replaced).
"""

from __future__ import annotations

import threading

from airloop_ros.pipeline.records import Snapshot
from airloop_ros.storage.database import KeyframeDatabase

__all__ = ["RetrievalState"]


class RetrievalState:
    """``db`` and ``query`` (the :class:`Snapshot` queries are embedded with); read and write both under ``lock``."""

    def __init__(self, db: KeyframeDatabase, query: Snapshot, reembed: bool):
        self.lock = threading.RLock()
        self.reembed = bool(reembed)
        self.db = db
        self.query = query
        self.install(db, query)

    @property
    def stale(self) -> bool:
        """With re-embedding: some descriptors are older than the query model (the re-embedder has work)."""
        with self.lock:
            return bool(self.reembed and len(self.db) and self.db.version < self.query.version)

    def install(self, db: KeyframeDatabase, query: Snapshot) -> None:
        """Make ``db`` and ``query`` the pair in use (a start or a load)."""
        with self.lock:
            self.db = db
            self.query = query

    def view(self) -> dict:
        """Sizes and versions at one moment (status)."""
        with self.lock:
            lag = self.db.lag(self.query.version)
            return {"database_size": len(self.db), "database_version": self.db.version,
                    "thumbnail_bytes": self.db.thumbnail_bytes(), "query_model_version": self.query.version,
                    "database_behind": lag["behind"], "database_max_age": lag["max_age"]}
