"""The node's keyframe database: descriptors for retrieval, the rest on disk.

Per keyframe it keeps id, stamp, environment, pose (or NaN), the camera frame
id and the model version of its descriptor in RAM, as one row of numpy columns
(no Python object per keyframe: saving and loading are column copies, and a
loaded state is checked column by column), beside the descriptor indexes; its
thumbnail and verification features live in the keyframe store
(:mod:`.blobs`). Versions are :mod:`.versions`, the saved form :mod:`.persistence`.

Retrieval goes through :class:`airloop_core.index.DescriptorIndex`, one per
environment when ``within_environment`` (poses of different environments
live in different maps, so a cross-environment "loop" has no meaning), else a
single index for everything.

Not thread-safe: callers serialise every use (in the node, the lock of
:class:`airloop_ros.pipeline.retrieval.RetrievalState`, which also guards the query
model); blobs may be read outside it by offset (:meth:`KeyframeDatabase.thumbnail_refs`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from airloop_core.geometry import as_pose
from airloop_core.index import DescriptorIndex, Match
from airloop_ros.storage.database.blobs import KeyframeBlobs
from airloop_ros.storage.database.names import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES, check_text
from airloop_ros.storage.database.persistence import DatabaseState
from airloop_ros.storage.database.versions import DescriptorVersions
from airloop_ros.storage.keyframe_store import KeyframeStore


@dataclass(frozen=True, slots=True)  # made on request from the database's columns (never stored)
class KeyframeRecord:
    id: int
    stamp_ns: int  # the image header stamp exactly (outputs copy it)
    stamp: float
    env: str
    pose: np.ndarray | None
    frame_id: str
    version: int  # model version of the keyframe's descriptor (when the record was taken)


# Per-keyframe columns (row = arrival order): name -> (dtype, shape of one row, value until it is set).
# Rows past the count are allocated, never written (so never resident): a new row sets every column.
_COLUMNS = {
    "ids": (np.uint64, (), 0),
    "stamps_ns": (np.int64, (), 0),
    "envs": (np.int32, (), 0),  # index into _strings
    "frames": (np.int32, (), 0),  # index into _strings
    "poses": (np.float64, (7,), np.nan),  # all NaN: no pose
    "versions": (np.int64, (), 0),  # model version of the row's descriptor
    "reached": (np.int64, (), 0),  # when the row reached that version (a counter): stalest() order
    "thumbs": (np.int64, (), -1),  # store offset of the thumbnail, -1: none
    "feats": (np.int64, (), -1),  # store offset of the verification features, -1: none
}


class KeyframeDatabase(KeyframeBlobs, DescriptorVersions, DatabaseState):
    """Keyframes for retrieval (see module docstring). ``store``: where blobs go (default: a temporary one).

    RAM per keyframe is a row of fixed-width numpy columns (:data:`_COLUMNS`,
    about 112 bytes, grown by half when full) beside the index's descriptor;
    :class:`KeyframeRecord` objects are made on request. Each distinct
    environment / frame id string is held once (``_strings``).
    """

    def __init__(self, dim: int, within_environment: bool = True, thumbnail_quality: int = 90,
                 keep_thumbnails: bool = True, store: KeyframeStore | None = None):
        if not 1 <= int(thumbnail_quality) <= 100:
            raise ValueError(f"thumbnail_quality must be in [1, 100], got {thumbnail_quality}")
        self.dim = int(dim)
        self.within_environment = bool(within_environment)
        self.thumbnail_quality = int(thumbnail_quality)
        self.keep_thumbnails = bool(keep_thumbnails)
        self._init_blobs(store)
        self._indexes: dict[str, DescriptorIndex] = {}
        self._cols = {name: np.full((0, *shape), fill, dtype) for name, (dtype, shape, fill) in _COLUMNS.items()}
        self._n = 0
        # ids strictly increasing / stamps non-decreasing in arrival order (always, for the node's keyframes):
        # lookups by bisection; otherwise by a scan
        self._ids_sorted = True
        self._stamps_sorted = True
        self._init_versions()
        self._strings: list[str] = []  # environments and frame ids, each distinct value once
        self._string_at: dict[str, int] = {}

    # ------------------------------------------------------------------ columns
    def _col(self, name: str) -> np.ndarray:
        """The live rows of column ``name`` (a view)."""
        return self._cols[name][:self._n]

    def _grow(self, extra: int) -> None:
        need = self._n + extra
        cap = len(self._cols["ids"])
        if need <= cap:
            return
        cap = max(need, cap + cap // 2, 64)
        for name, (dtype, shape, _) in _COLUMNS.items():
            col = np.empty((cap, *shape), dtype)
            col[:self._n] = self._cols[name][:self._n]
            self._cols[name] = col

    def _new_rows(self, n: int) -> None:
        """``n`` more rows, every column at its value until set (a loaded state's rows, filled after)."""
        a = self._n
        self._grow(n)
        self._n = a + n
        for name, (_, _, fill) in _COLUMNS.items():
            self._cols[name][a:self._n] = fill

    def _intern(self, s: str) -> int:
        i = self._string_at.get(s)
        if i is None:
            i = self._string_at[s] = len(self._strings)
            self._strings.append(s)
        return i

    def _row(self, kid) -> int | None:
        """Row of keyframe ``kid``, None when it is not stored."""
        kid = int(kid)
        if self._n == 0 or not 0 <= kid < 1 << 64:
            return None
        ids = self._col("ids")
        if self._ids_sorted:
            i = int(np.searchsorted(ids, np.uint64(kid)))
            return i if i < self._n and int(ids[i]) == kid else None
        hit = np.flatnonzero(ids == np.uint64(kid))
        return int(hit[0]) if len(hit) else None

    def _sorter(self):
        """None when the id column is sorted, else the argsort that sorts it (for :func:`~.persistence.rows_of`)."""
        return None if self._ids_sorted else np.argsort(self._col("ids"), kind="stable")

    # ------------------------------------------------------------------ records
    def _key(self, env: str) -> str:
        return env if self.within_environment else ""

    def __len__(self) -> int:
        return self._n

    def __contains__(self, kid: int) -> bool:
        return self._row(kid) is not None

    def record(self, kid: int) -> KeyframeRecord:
        row = self._row(kid)
        if row is None:
            raise KeyError(f"keyframe {kid} is not in the database")
        c = self._cols
        pose = c["poses"][row]
        stamp_ns = int(c["stamps_ns"][row])
        return KeyframeRecord(int(kid), stamp_ns, stamp_ns * 1e-9, self._strings[c["envs"][row]],
                              None if np.isnan(pose[0]) else pose.copy(), self._strings[c["frames"][row]],
                              int(c["versions"][row]))

    def ids_at_stamps(self, stamps_ns) -> list[int | None]:
        """For each of ``stamps_ns``, the keyframe whose image is stamped so (the newest if several),
        or None (one vectorised lookup for a whole path)."""
        s = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        if self._n == 0 or len(s) == 0:
            return [None] * len(s)
        st, ids = self._col("stamps_ns"), self._col("ids")
        if self._stamps_sorted:
            row = np.searchsorted(st, s, side="right") - 1  # the newest at an equal stamp
        else:
            order = np.argsort(st, kind="stable")  # equal stamps keep arrival order: the newest is last
            row = order[np.maximum(np.searchsorted(st, s, side="right", sorter=order) - 1, 0)]
        row = np.maximum(row, 0)
        hit = st[row] == s
        return [int(k) if h else None for k, h in zip(ids[row].tolist(), hit.tolist())]

    def ids(self) -> list[int]:
        """Every keyframe id, ascending (= insertion order)."""
        ids = self._col("ids")
        return (ids if self._ids_sorted else np.sort(ids)).tolist()

    def bookkeeping_bytes(self) -> int:
        """RAM of the per-keyframe columns (allocated capacity) and the distinct strings: what the database
        holds beside its indexes (descriptors, their ids and stamps)."""
        return sum(c.nbytes for c in self._cols.values()) + sum(len(s) for s in self._strings)

    # ------------------------------------------------------------------ add / query
    def add(self, kid: int, stamp_ns: int, env: str, pose, frame_id: str, descriptor: np.ndarray,
            version: int, thumbnail_rgb: np.ndarray | None, thumbnail_jpeg: bytes | None = None) -> None:
        """Insert one keyframe (ids must be new; the index refuses duplicates).

        The thumbnail is given as an image (encoded here) or as ready JPEG bytes
        (from :meth:`make_thumbnail`); it is kept only with ``keep_thumbnails``.
        """
        kid = int(kid)
        p = self._checked(kid, env, frame_id, pose)
        stamp_ns, version = int(stamp_ns), int(version)
        jpeg = self._thumbnail_jpeg(thumbnail_rgb, thumbnail_jpeg)
        self._index(self._key(env)).add([kid], np.asarray(descriptor, dtype=np.float32)[None], [stamp_ns * 1e-9])
        self._grow(1)
        row, c = self._n, self._cols
        if row:
            self._ids_sorted &= kid > int(c["ids"][row - 1])
            self._stamps_sorted &= stamp_ns >= int(c["stamps_ns"][row - 1])
        c["ids"][row], c["stamps_ns"][row] = kid, stamp_ns
        c["envs"][row], c["frames"][row] = self._intern(str(env)), self._intern(str(frame_id))
        c["poses"][row] = np.nan if p is None else p
        c["thumbs"][row] = c["feats"][row] = -1
        self._new_row_version(row, version)
        self._n += 1
        if jpeg is not None:
            self._keep_thumbnail(row, kid, jpeg)

    def _checked(self, kid: int, env: str, frame_id: str, pose) -> np.ndarray | None:
        """A new keyframe's validated pose (None: none); ValueError/TypeError naming what is wrong."""
        check_text("environment name", env, MAX_ENVIRONMENT_BYTES)
        check_text("frame_id", frame_id, MAX_FRAME_ID_BYTES)
        if not 0 <= kid < 1 << 64:
            raise ValueError(f"keyframe id {kid} is not a uint64")
        if self._row(kid) is not None:
            raise ValueError(f"keyframe {kid} is already in the database")
        return None if pose is None else as_pose(pose, f"keyframe {kid} pose")

    def _index(self, key: str) -> DescriptorIndex:
        index = self._indexes.get(key)
        if index is None:
            index = self._indexes[key] = DescriptorIndex(self.dim, exact=None)
        return index

    def wait_built(self, timeout: float | None = None) -> bool:
        """Wait until no index has an approximate build in flight (True), or ``timeout`` seconds passed
        (False). Queries never wait for one: they are answered exactly meanwhile."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for index in list(self._indexes.values()):
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not index.wait_built(left):
                return False
        return True

    def query(self, descriptor, env: str, stamp: float, k: int, min_similarity: float,
              exclude_recent_s: float, exclude_recent_n: int) -> list[Match]:
        """Best matches of ``descriptor`` among earlier keyframes (see DescriptorIndex.query)."""
        index = self._indexes.get(self._key(env))
        if index is None or len(index) == 0:
            return []
        return index.query(np.asarray(descriptor, dtype=np.float32), k=k, min_similarity=min_similarity,
                           exclude_recent_s=exclude_recent_s, exclude_recent_n=exclude_recent_n,
                           now_stamp=float(stamp))

    def similarities(self, descriptor, ids) -> np.ndarray:
        """Cosine of ``descriptor`` with the stored descriptors of ``ids`` (each in its own environment's index)."""
        ids = [int(i) for i in ids]
        out = np.zeros(len(ids), np.float32)
        by_key: dict[str, list[int]] = {}
        for j, kid in enumerate(ids):
            by_key.setdefault(self._key(self.record(kid).env), []).append(j)
        for key, rows in by_key.items():
            out[rows] = self._indexes[key].similarities(descriptor, [ids[j] for j in rows])
        return out

    def layout(self) -> dict[str, list[int]]:
        """Index key -> ids in insertion order (a copy)."""
        return {k: index.ids().tolist() for k, index in self._indexes.items()}
