"""The re-embedder thread (``reembed.enabled``): database descriptors follow the model, in one swap.

When the trainer's newest snapshot is ``reembed.min_version_delta`` steps
ahead of the database (or a loaded database is stale), every stored
keyframe's descriptor is recomputed from its thumbnail with that snapshot in
``reembed.batch_size`` chunks outside the retrieval lock (retrieval goes on
with the old pair meanwhile); the keyframes added in the meantime are caught
up the same way, and once fewer than one chunk is left the rest is done under
the lock, where descriptors and query model are swapped together. Queries and
database therefore always come from one model version (the ``model_version``
of each candidate).

A database holding keyframes without thumbnails (saved by a node that did not
re-embed) cannot be recomputed: its query model then stays where it is -- a
newer model would describe queries differently from the stored keyframes --
training goes on, and a WARN plus the ``reembeds_blocked`` count (once per
database) say so, until a load installs another database.

State: the wake condition ``_cond`` and the database found unable to
re-embed (``_blocked``, read and written under the retrieval lock).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from .records import Snapshot
from .retrieval import RetrievalState
from .stats import Stats

__all__ = ["Reembedder"]


class Reembedder:
    """``run()`` is the thread body, until ``stop`` is set; :meth:`reembed_now` one full re-embed.

    Callables: ``embed(snapshot, frames) -> (B, D)``; ``latest() -> Snapshot``.
    """

    def __init__(self, params: dict, retrieval: RetrievalState, stats: Stats, log,
                 embed: Callable[[Snapshot, np.ndarray], np.ndarray], latest: Callable[[], Snapshot],
                 stop: threading.Event, busy: Callable[[], bool] | None = None):
        self.p = params
        # Re-embedding is training's cost: it yields the CPU to retrieval and verification.
        self.busy = busy or (lambda: False)
        self.retrieval = retrieval
        self.stats = stats
        self.log = log
        self.embed = embed
        self.latest = latest
        self.stop = stop
        self._cond = threading.Condition()
        self._blocked = None

    def _yield(self) -> bool:
        """Wait while retrieval or verification has work queued; False once stopping."""
        while self.busy() and not self.stop.is_set():
            self.stop.wait(0.02)
        return not self.stop.is_set()

    def notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def due(self) -> bool:
        latest = self.latest()
        r = self.retrieval
        with r.lock:
            if r.db is self._blocked:
                return False
            if r.stale:
                return True
            return latest.version - r.db.version >= self.p["reembed.min_version_delta"] and latest is not r.query

    def run(self) -> None:
        while not self.stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self.stop.is_set() or self.due(), timeout=1.0)
            if self.stop.is_set():
                return
            if not self.due():
                continue
            self.reembed_now(self.latest())

    def reembed_now(self, snap: Snapshot | None = None) -> bool:
        """Re-embed the whole database with ``snap`` (default the newest) and make it the query model.

        True when done; False when there was nothing to recompute (an empty
        database takes ``snap`` as its query model at once), the database
        cannot be re-embedded (the pair is left as it is), a load replaced the
        database meanwhile, or the engine stopped.
        """
        snap = snap or self.latest()
        t0 = time.monotonic()
        r = self.retrieval
        with r.lock:
            db = r.db
            r.stale = False
            if not len(db):
                r.query = snap
                db.version = snap.version
                return False
            if not db.can_reembed():
                if self._blocked is not db:
                    self._blocked = db
                    self.stats.count("reembeds_blocked")
                    self.log.warning(f"keyframes in the database have no thumbnail (saved without re-embedding): "
                                     f"their descriptors cannot be recomputed, so queries stay on model version "
                                     f"{r.query.version} while training goes on")
                return False
        bs = self.p["reembed.batch_size"]
        done: dict[str, list[np.ndarray]] = {}
        n_done: dict[str, int] = {}

        def todo(layout):
            return {k: ids[n_done.get(k, 0):] for k, ids in layout.items() if len(ids) > n_done.get(k, 0)}

        while True:
            if not self._yield():
                return False
            with r.lock:
                if r.db is not db:
                    return False  # a load replaced the database meanwhile: this work is stale
                left = todo(db.layout())
                if sum(len(v) for v in left.values()) <= bs:
                    for key, ids in left.items():  # the last few, under the lock
                        done.setdefault(key, []).append(self.embed(snap, db.thumbnails(ids)))
                        n_done[key] = n_done.get(key, 0) + len(ids)
                    out = {k: np.concatenate(v) for k, v in done.items()}
                    db.replace_descriptors(out, snap.version)
                    r.query = snap
                    break
            for key, ids in left.items():
                for i in range(0, len(ids), bs):
                    if not self._yield():
                        return False
                    with r.lock:
                        if r.db is not db:
                            return False
                        thumbs = db.thumbnails(ids[i:i + bs])
                    done.setdefault(key, []).append(self.embed(snap, thumbs))
                    n_done[key] = n_done.get(key, 0) + len(thumbs)
        dt = time.monotonic() - t0
        n = sum(n_done.values())
        self.stats.count("reembeds")
        self.stats.set("last_reembed_s", dt)
        self.stats.set("last_reembed_keyframes", n)
        self.log.debug(f"re-embedded {n} keyframes with model version {snap.version} in {dt:.2f} s")
        return True
