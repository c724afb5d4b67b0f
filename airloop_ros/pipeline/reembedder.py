"""The re-embedder thread (``reembed.enabled``): database descriptors follow the model, a slice at a time.

When the trainer's newest snapshot is ``reembed.min_version_delta`` steps
ahead of the query model, the query model moves to it at once (new keyframes
are described with it from then on); the stored keyframes follow in slices
(:meth:`Reembedder.step`): at most ``reembed.batch_size`` of the stalest
keyframes (oldest model version first) have their thumbnails read from the
store and embedded with the query model outside the retrieval lock, and only
writing their new descriptors takes the lock. Retrieval goes on between
slices (and the re-embedder yields to it, like the trainer, while retrieval
or verification has work queued), against a database whose keyframes may be
at several versions: each match's record carries its descriptor's version
beside the query's ``model_version``. A slice never touches more than
``batch_size`` keyframes, whatever the database's size.

A database holding keyframes without thumbnails (saved by a node that did not
re-embed) cannot be recomputed: its query model then stays where it is -- a
newer model would describe queries differently from the stored keyframes --
training goes on, and a WARN plus the ``reembeds_blocked`` count (once per
database) say so, until a load installs another database.

State: the wake condition ``_cond`` (it guards ``_target``, a model another
thread asked this one to move to: :meth:`Reembedder.move_to`), the database
found unable to re-embed (``_blocked``) and the start of the current catch-up
(``_since``), all this thread's except ``_blocked`` (read and written under the
retrieval lock).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from airloop_ros.pipeline.records import Snapshot
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.pipeline.trunk_cache import TrunkCache
from airloop_ros.settings import ReembedConfig

__all__ = ["Reembedder"]


class Reembedder:
    """``run()`` is the thread body, until ``stop`` is set; :meth:`step` one slice; :meth:`reembed_now` all of them.

    Callables: ``embed(snapshot, frames) -> (B, D)``; ``latest() -> Snapshot``.
    """

    def __init__(self, cfg: ReembedConfig | dict, retrieval: RetrievalState, stats: Stats, log,
                 embed: Callable[[Snapshot, np.ndarray], np.ndarray], latest: Callable[[], Snapshot],
                 stop: threading.Event, busy: Callable[[], bool] | None = None, trunk: TrunkCache | None = None):
        # bench/bench_reembed.py passes the node's flat parameters: their reembed section
        self.cfg = cfg if isinstance(cfg, ReembedConfig) else ReembedConfig.from_params(cfg)
        # With frozen stages: cached trunk outputs need only the head (None: ``embed`` on thumbnails).
        self.trunk = trunk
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
        self._since: float | None = None
        self._target: Snapshot | None = None   # a model to move to at once (move_to), taken by this thread

    def _yield(self) -> bool:
        """Wait while retrieval or verification has work queued; False once stopping."""
        while self.busy() and not self.stop.is_set():
            self.stop.wait(0.02)
        return not self.stop.is_set()

    def notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def move_to(self, snap: Snapshot) -> None:
        """Have this thread move the query model to ``snap`` now, whatever ``reembed.min_version_delta``
        says (a consolidated model), and re-embed towards it; returns at once."""
        with self._cond:
            self._target = snap
            self._cond.notify_all()

    def due(self) -> bool:
        if self._target is not None:
            return True
        latest = self.latest()
        r = self.retrieval
        with r.lock:
            if r.db is self._blocked:
                return False
            if r.stale:
                return True
            return latest is not r.query and latest.version - r.query.version >= self.cfg.min_version_delta

    def run(self) -> None:
        while not self.stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self.stop.is_set() or self.due(), timeout=1.0)
            while self._yield() and self.due():
                with self._cond:
                    target, self._target = self._target, None
                if not self.step(target):
                    break

    def _can_follow(self, db) -> bool:
        """Under the lock: False (warned once per database) when ``db`` holds keyframes without thumbnails."""
        if db.can_reembed():
            return True
        if self._blocked is not db:
            self._blocked = db
            self.stats.count("reembeds_blocked")
            self.log.warning(f"keyframes in the database have no thumbnail (saved without re-embedding): "
                             f"their descriptors cannot be recomputed, so queries stay on model version "
                             f"{self.retrieval.query.version} while training goes on")
        return False

    def step(self, snap: Snapshot | None = None) -> int:
        """One slice: the query model moves to ``snap`` (default: the newest snapshot, once it is
        ``reembed.min_version_delta`` ahead; never back to an older one), then up to
        ``reembed.batch_size`` of the stalest keyframes are re-embedded with it. Returns how many
        were (0: nothing stale, the database cannot be re-embedded, or a load replaced it meanwhile)."""
        r = self.retrieval
        with r.lock:
            db = r.db
            if not self._can_follow(db):
                return 0
            target = snap or self.latest()
            ahead = target.version - r.query.version
            due = snap is not None or ahead >= self.cfg.min_version_delta or not len(db)
            if target is not r.query and ahead >= 0 and due:
                r.query = target
                if not len(db):
                    db.version = target.version
            query = r.query
            ids = db.stalest(self.cfg.batch_size, query.version)
            if not ids:
                return 0
            refs = db.thumbnail_refs(ids)
        if self._since is None:
            self._since = time.monotonic()
        # reading and embedding outside the lock: the store is append-only, the rows are only ever
        # written by this thread
        computed: dict[int, np.ndarray] = {}
        try:
            if self.trunk is None:
                descs = self.embed(query, db.read_thumbnails(refs))
            else:
                descs, computed = self._embed_cached(query, db, ids, refs)
        except (OSError, ValueError):
            with r.lock:
                if r.db is not db:
                    return 0  # a load replaced the database and closed its store meanwhile
            raise
        with r.lock:
            if r.db is not db:
                return 0  # a load replaced the database meanwhile: this work is stale
            for kid, f in computed.items():
                self.trunk.put(db, kid, f)
            n = db.update_descriptors(ids, descs, query.version)
            lag = db.lag(query.version)
        self.stats.count("reembed_slices")
        self.stats.count("reembedded_keyframes", n)
        self.stats.set("database_behind", lag["behind"])
        self.stats.set("database_max_age", lag["max_age"])
        if lag["behind"] == 0:
            dt = time.monotonic() - self._since
            self._since = None
            self.stats.count("reembeds")
            self.stats.set("last_reembed_s", dt)
            self.log.debug(f"database caught up with model version {query.version} in {dt:.2f} s")
        return n

    def _embed_cached(self, query: Snapshot, db, ids: list[int], refs) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Descriptors of ``ids`` from their cached trunk outputs, the trunk run on the thumbnails of
        those without one; also those new outputs, for the caller to cache (under the lock)."""
        cached = self.trunk.get(db, ids)
        missing = [i for i, kid in enumerate(ids) if kid not in cached]
        computed: dict[int, np.ndarray] = {}
        if missing:
            feats = self.trunk.compute(query, db.read_thumbnails([refs[i] for i in missing]))
            computed = {ids[i]: f for i, f in zip(missing, feats)}
            self.stats.count("trunk_cache_misses", len(missing))
        feats = np.stack([cached[k] if k in cached else computed[k] for k in ids])
        return self.trunk.describe_features(query, feats), computed

    def reembed_now(self, snap: Snapshot | None = None) -> bool:
        """Move the query model to ``snap`` (default the newest) and re-embed, slice by slice, until every
        keyframe is at its version. True when that happened; False when there was nothing to recompute
        (an empty database takes ``snap`` as its query model at once), the database cannot be
        re-embedded (the pair is left as it is), a load replaced the database, or the engine stopped."""
        snap = snap or self.latest()
        r = self.retrieval
        done = 0
        while self._yield():
            n = self.step(snap)
            if not n:
                break
            done += n
        with r.lock:
            return bool(done) and not r.stale
