"""Frozen-trunk outputs of the stored keyframes, so that following the model costs only the trained part.

With ``model.freeze_stages`` > 0 the first stages of the backbone never change
while the node trains (:mod:`airloop_core.model.descriptor`), and they are
most of a forward pass. A node that caches them describes a keyframe as
``embed_trunk_features(model, trunk_features(model, image))``
(:mod:`airloop_core.model.embed`): the worker runs the trunk once per keyframe,
and that one output gives the query descriptor, the trainer's memory item
(``training.store`` 'features', :meth:`LifelongLearner.push_features`) and this
cache's entry. The re-embedder then runs only the head on cached keyframes;
for the others (a database loaded from a state, or keyframes past the bound)
it decodes the thumbnail, runs the trunk as before and caches the result.

Bounded by ``reembed.trunk_cache_mb``: past it new keyframes are not cached
(counted as ``trunk_cache_full``; they are re-embedded from their thumbnails),
``trunk_cache_bytes`` is the gauge. In RAM only: a saved state holds the
thumbnails, from which the first re-embedding after a load fills the cache.

Tied to one database object: keyframe ids restart with another database (a
state load installs one), so a put with a database other than the one the
cache holds empties it first (callers put under the retrieval lock, for the
current database), and a get for another database finds nothing.

State: id -> features, their bytes and the database they belong to, under
this object's lock (the worker puts, the re-embedder gets and puts).
"""

from __future__ import annotations

import threading

import numpy as np

from airloop_core.model.embed import embed_trunk_features, trunk_features
from airloop_ros.pipeline.records import Snapshot
from airloop_ros.ros.stats import Stats

__all__ = ["TrunkCache"]


class TrunkCache:
    """Trunk features of keyframes by id, for the database ``db`` they were put with (module docstring)."""

    def __init__(self, max_bytes: int, stats: Stats):
        """``max_bytes`` 0: describe in the split form, cache nothing (``put`` is a no-op)."""
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0:
            raise ValueError(f"max_bytes must be an int >= 0, got {max_bytes!r}")
        self.max_bytes = max_bytes
        self.stats = stats
        self._lock = threading.Lock()
        self._db = None
        self._features: dict[int, np.ndarray] = {}
        self._bytes = 0

    # ------------------------------------------------------------------ embedding
    @staticmethod
    def compute(snap: Snapshot, frames: np.ndarray) -> np.ndarray:
        """Trunk features (B, C, h, w) float16 of uint8 frames with a snapshot's model."""
        return trunk_features(snap.model, frames)

    @staticmethod
    def describe(snap: Snapshot, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(trunk features (B, C, h, w) float16, descriptors (B, D)) of uint8 frames with a snapshot."""
        feats = trunk_features(snap.model, frames)
        return feats, embed_trunk_features(snap.model, feats)

    @staticmethod
    def describe_features(snap: Snapshot, features: np.ndarray) -> np.ndarray:
        """Descriptors (B, D) of trunk features with a snapshot's model."""
        return embed_trunk_features(snap.model, features)

    # ------------------------------------------------------------------ entries
    def _bind(self, db) -> None:
        """Under the lock: empty the cache when ``db`` is not the database it holds entries of."""
        if db is not self._db:
            self._db = db
            self._features.clear()
            self._bytes = 0
            self.stats.set("trunk_cache_bytes", 0)

    def put(self, db, kid: int, features: np.ndarray) -> bool:
        """Keep keyframe ``kid``'s features (C, h, w) float16 (copied); False when the bound is reached."""
        if not self.max_bytes:
            return False
        f = np.array(features, dtype=np.float16)
        with self._lock:
            self._bind(db)
            kid = int(kid)
            old = self._features.get(kid)
            size = f.nbytes - (old.nbytes if old is not None else 0)
            if self._bytes + size > self.max_bytes:
                self.stats.count("trunk_cache_full")
                return False
            self._features[kid] = f
            self._bytes += size
            self.stats.set("trunk_cache_bytes", self._bytes)
            return True

    def get(self, db, ids) -> dict[int, np.ndarray]:
        """The cached features of those of ``ids`` that have them (none for another database)."""
        with self._lock:
            if db is not self._db:
                return {}
            return {int(k): self._features[int(k)] for k in ids if int(k) in self._features}

    def __len__(self) -> int:
        with self._lock:
            return len(self._features)

    @property
    def nbytes(self) -> int:
        with self._lock:
            return self._bytes
