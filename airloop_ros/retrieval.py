"""The keyframe database and the query model, as one pair under one lock.

Every descriptor in the database and every query descriptor must come from
one model version (with re-embedding on), so the two are only ever replaced
together: the re-embedder swaps new descriptors and their model in one step,
a state load installs a loaded database with the loaded model. The worker
holds :attr:`RetrievalState.lock` from embedding a keyframe to adding it, so
it never sees half of a swap.

``lock`` is re-entrant: a load holds it while reading the files and
installing the new pair (the worker waits rather than adding keyframes to a
database that is about to be replaced).
"""

from __future__ import annotations

import threading

from .database import KeyframeDatabase
from .records import Snapshot

__all__ = ["RetrievalState"]


class RetrievalState:
    """``db``, ``query`` (the :class:`Snapshot` queries are embedded with) and ``stale``.

    ``stale``: the database's descriptors were made by another model than
    ``query`` (a loaded database older than the loaded learner) and are to be
    recomputed first thing; the re-embedder clears it. Read and write all three
    under ``lock``.
    """

    def __init__(self, db: KeyframeDatabase, query: Snapshot, reembed: bool):
        self.lock = threading.RLock()
        self.reembed = bool(reembed)
        self.db = db
        self.query = query
        self.stale = False
        self.install(db, query)

    def install(self, db: KeyframeDatabase, query: Snapshot) -> None:
        """Make ``db`` and ``query`` the pair in use (a start or a load)."""
        with self.lock:
            self.db = db
            self.query = query
            self.stale = bool(len(db) and db.version != query.version and self.reembed)

    def view(self) -> dict:
        """Sizes and versions at one moment (status)."""
        with self.lock:
            return {"database_size": len(self.db), "database_version": self.db.version,
                    "thumbnail_bytes": self.db.thumbnail_bytes(), "query_model_version": self.query.version}
