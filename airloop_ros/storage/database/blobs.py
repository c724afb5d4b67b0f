"""What the keyframe database keeps in its :class:`~airloop_ros.storage.keyframe_store.KeyframeStore`.

Per keyframe, a JPEG thumbnail (at the model's input size, so the descriptor
can be recomputed when the model improves) and its verification features;
RAM holds one store offset per blob (the ``thumbs`` and ``feats`` columns,
-1: none). The store is append-only, so blobs may be read outside the
caller's lock by offset (:meth:`KeyframeBlobs.thumbnail_refs`).
"""

from __future__ import annotations

import numpy as np

from airloop_core.verification import LocalFeatures
from airloop_ros.storage.database.thumbnails import decode_thumbnail, encode_thumbnail
from airloop_ros.storage.database.feature_blobs import pack_features, unpack_features
from airloop_ros.storage.keyframe_store import FEATURES, THUMBNAIL, KeyframeStore


class KeyframeBlobs:
    """The blob part of :class:`~airloop_ros.storage.database.KeyframeDatabase`: its store and what is in it."""

    def _init_blobs(self, store: KeyframeStore | None) -> None:
        self._store = store
        self._n_thumbs = 0
        self._thumb_bytes = 0
        self._feat_bytes = 0

    @property
    def store(self) -> KeyframeStore:
        if self._store is None:
            self._store = KeyframeStore.temporary()
        return self._store

    def has_store(self) -> bool:
        """Whether a store has been made or given yet (a temporary one is made at the first blob)."""
        return self._store is not None

    def use_store(self, store: KeyframeStore) -> None:
        """Keep blobs in ``store`` from the start (only before the first blob: offsets never move)."""
        if self._store is not None:
            raise ValueError("the database has a keyframe store already")
        self._store = store

    def release_store(self) -> None:
        """Let another node write to the store file (this one stopped); reads and a later write still work."""
        if self._store is not None:
            self._store.release()

    def close_store(self) -> None:
        """Release the store (its file and lock); the database reads no blobs after this."""
        if self._store is not None:
            self._store.close()

    # ------------------------------------------------------------------ thumbnails
    def make_thumbnail(self, rgb: np.ndarray) -> tuple[bytes, np.ndarray]:
        """(JPEG bytes, decoded image): what is stored, and what re-embedding will see.

        Describing the decoded image rather than the original keeps a keyframe's
        descriptor identical whether it was computed on arrival or re-embedded
        later (JPEG rounding would otherwise shift it).
        """
        data = encode_thumbnail(rgb, self.thumbnail_quality)
        return data, decode_thumbnail(data)

    def _thumbnail_jpeg(self, rgb: np.ndarray | None, jpeg: bytes | None) -> bytes | None:
        """The JPEG to keep for a new keyframe (given ready, or encoded from ``rgb``); None: none kept."""
        if not self.keep_thumbnails:
            return None
        if jpeg is not None:
            return bytes(jpeg)
        if rgb is not None:
            return encode_thumbnail(rgb, self.thumbnail_quality)
        return None

    def _keep_thumbnail(self, row: int, kid: int, jpeg: bytes) -> None:
        self._cols["thumbs"][row] = self.store.append(kid, THUMBNAIL, jpeg)
        self._thumb_bytes += len(jpeg)
        self._n_thumbs += 1

    def thumbnail_bytes(self) -> int:
        """Bytes of the thumbnails in the store (not in RAM)."""
        return self._thumb_bytes

    def thumbnail_refs(self, ids) -> list[tuple[int, int]]:
        """(keyframe id, store offset) of each thumbnail: read them with :meth:`read_thumbnails` outside the
        caller's lock (the store is append-only). KeyError when one was not kept."""
        ids = [int(i) for i in ids]
        rows = [self._row(i) for i in ids]
        offs = [-1 if r is None else int(self._cols["thumbs"][r]) for r in rows]
        missing = [i for i, o in zip(ids, offs) if o < 0]
        if missing:
            raise KeyError(f"no thumbnail stored for keyframes {missing[:5]} (keep_thumbnails off?)")
        return list(zip(ids, offs))

    def read_thumbnails(self, refs: list[tuple[int, int]]) -> np.ndarray:
        """Decoded thumbnails (n, h, w, 3) at :meth:`thumbnail_refs`."""
        store = self.store
        return np.stack([decode_thumbnail(store.read(off, kid, THUMBNAIL)) for kid, off in refs])

    def thumbnails(self, ids) -> np.ndarray:
        """Decoded thumbnails (n, h, w, 3) of ``ids``; KeyError when one was not kept."""
        return self.read_thumbnails(self.thumbnail_refs(ids))

    def can_reembed(self) -> bool:
        return self._n_thumbs == self._n

    # ------------------------------------------------------------------ features
    def set_features(self, kid: int, features: LocalFeatures) -> None:
        """Keep a stored keyframe's verification features (KeyError for an unknown keyframe)."""
        row = self._row(kid)
        if row is None:
            raise KeyError(f"keyframe {kid} is not in the database")
        if not isinstance(features, LocalFeatures):
            raise TypeError(f"features must be LocalFeatures, got {type(features).__name__}")
        blob = pack_features(features)
        self._cols["feats"][row] = self.store.append(int(kid), FEATURES, blob)
        self._feat_bytes += len(blob)

    def features(self, kid: int) -> LocalFeatures | None:
        """The keyframe's verification features (read from the store), None when it has none."""
        row = self._row(kid)
        off = -1 if row is None else int(self._cols["feats"][row])
        if off < 0:
            return None
        return unpack_features(self.store.read(off, int(kid), FEATURES))
