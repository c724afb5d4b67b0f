"""The node's keyframe database: descriptors for retrieval, the rest on disk.

Per keyframe it keeps id, stamp, environment, pose (or NaN), the camera frame
id and the model version of its descriptor in RAM, as one row of numpy columns
(no Python object per keyframe: saving and loading are column copies, and a
loaded state is checked column by column), beside the descriptor indexes; its
JPEG thumbnail (at the model's input size, so the descriptor can
be recomputed when the model improves) and its verification features live in
a :class:`~airloop_ros.keyframe_store.KeyframeStore` (an append-only file;
RAM holds one offset per blob).

Per-keyframe model versions: re-embedding moves a few keyframes at a time
(:meth:`KeyframeDatabase.update_descriptors`, the stalest first:
:meth:`KeyframeDatabase.stalest`), so the database holds descriptors of
several versions while it catches up; :attr:`KeyframeDatabase.version` is the
oldest of them and :meth:`KeyframeDatabase.lag` says how far behind a model
version the rows are. Each query result's record carries the version of the
matched descriptor.

Retrieval goes through :class:`airloop_core.index.DescriptorIndex`, one per
environment when ``within_environment`` (poses of different environments
live in different maps, so a cross-environment "loop" has no meaning), else a
single index for everything.

Not thread-safe: callers serialise every use (in the node, the lock of
:class:`airloop_ros.retrieval.RetrievalState`, which also guards the query
model); blobs may be read outside it by offset (:meth:`KeyframeDatabase.thumbnail_refs`).

Strings are bounded (:data:`MAX_FRAME_ID_BYTES`, :data:`MAX_ENVIRONMENT_BYTES`,
UTF-8) and stored once each: the saved arrays hold a table of the distinct
strings (UTF-8 bytes + offsets) and per-keyframe int32 indices into it, so one
long value costs its own length once, not once per row.

Saved form: :meth:`KeyframeDatabase.state_arrays` is a flat dict of named numpy
arrays, the section of a node state file the database owns (see
:mod:`airloop_ros.node_state`); format 3 holds, per keyframe, the offsets of its
thumbnail and features in the store (-1: none) and the store's id and
committed length (``store_id``, ``store_length``): the state is that file and
its store together. Formats 1 and 2 held the blobs in the arrays
(``thumb_*``, ``feat_*``); they still load, their blobs copied into a store.
:meth:`KeyframeDatabase.save` / :meth:`KeyframeDatabase.load` are the
``.npz`` form (a store beside it), also read from an older ``.keyframes.npz`` sidecar.
"""

from __future__ import annotations

import io
import struct
import time
from dataclasses import dataclass

import numpy as np

from airloop_core.atomic import atomic_write_bytes
from airloop_core.checkpoint import is_checkpoint, load_checkpoint
from airloop_core.geometry import as_pose
from airloop_core.index import DescriptorIndex, Match
from airloop_core.verification import LocalFeatures
from airloop_core.verification.features import KINDS as FEATURE_KINDS

from .conversions import decode_thumbnail, encode_thumbnail
from .keyframe_store import FEATURES, HEADER_BYTES, THUMBNAIL, KeyframeStore, remove_unreferenced, store_name

__all__ = ["KeyframeRecord", "KeyframeDatabase", "MAX_ENVIRONMENT_BYTES", "MAX_FRAME_ID_BYTES", "check_name",
           "text_too_long"]

_FORMAT = 3  # 1: fixed-width np.str_ columns; 2: blobs inside the arrays (both still read)
_READABLE = (1, 2, 3)

# Limits on the strings a keyframe carries (one message must not be able to bloat
# every saved row or the memory): a camera frame id, an environment name.
MAX_FRAME_ID_BYTES = 256
MAX_ENVIRONMENT_BYTES = 128


def text_too_long(value: str, limit: int) -> int | None:
    """The UTF-8 length of ``value`` when it exceeds ``limit`` bytes, else None."""
    if len(value) <= limit // 4:  # at most 4 bytes per code point: surely short enough
        return None
    if len(value) > limit:  # at least 1 byte per code point; do not encode a huge string
        return len(value.encode("utf-8", "surrogatepass")) if len(value) <= 4 * limit else len(value)
    n = len(value.encode("utf-8", "surrogatepass"))
    return n if n > limit else None


def check_name(value, what: str, limit: int, reject, empty_reason: str, long_reason: str) -> str:
    """``value`` when a non-blank str of at most ``limit`` UTF-8 bytes; otherwise raises
    ``reject(reason, message)`` (a ReasonError class: the reason is its drop counter's key)."""
    if not isinstance(value, str) or not value.strip():
        raise reject(empty_reason, f"{what} must be a non-empty string")
    n = text_too_long(value, limit)
    if n is not None:
        raise reject(long_reason, f"{what} is {n} bytes (UTF-8) or more; the limit is {limit} bytes")
    return value


def _check_text(what: str, value: str, limit: int) -> str:
    if not isinstance(value, str):
        raise TypeError(f"{what} must be a str, got {type(value).__name__}")
    n = text_too_long(value, limit)
    if n is not None:
        raise ValueError(f"{what} is {n}{'+' if len(value) > 4 * limit else ''} bytes (UTF-8); the limit is {limit}")
    return value


def _read_string_table(a: dict, source: str) -> list[str]:
    off, data = a["str_offsets"], a["str_data"]
    if off.ndim != 1 or len(off) < 1 or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != len(data):
        raise ValueError(f"keyframe database {source}: string table offsets are inconsistent")
    raw = data.tobytes()
    try:
        return [raw[off[i]:off[i + 1]].decode("utf-8", "surrogatepass") for i in range(len(off) - 1)]
    except UnicodeDecodeError as exc:
        raise ValueError(f"keyframe database {source}: string table is not UTF-8 ({exc})") from None


# Verification features as one blob: LocalFeatures.to_arrays() as named arrays, so an array the features
# gain later is kept without a change here. Blob: _FEAT_MAGIC | u16 count | per array: u8 name length,
# name, u8 dtype length, dtype (numpy's str, e.g. '<f4'), u8 ndim, ndim x u64 shape, the bytes (C order).
# Stores written before it hold the fixed layout of _FEAT_HEAD (no magic; its first byte is a kind index).
_FEAT_MAGIC = b"LFA2"
_FEAT_DTYPE_KINDS = "biufU"  # booleans, integers, floats, text (the kind): never objects
_FEAT_HEAD = struct.Struct("<BBBxIII3f")  # old blobs: kind, has_depth, has_colour, n, height, width, white


def pack_features(f: LocalFeatures) -> bytes:
    """``f`` as bytes for the store (:func:`unpack_features` restores it bit for bit, every array of it)."""
    arrays = f.to_arrays()
    parts = [_FEAT_MAGIC, struct.pack("<H", len(arrays))]
    for name, value in arrays.items():
        arr = np.asarray(value, order="C")  # (ascontiguousarray would make the 0-d kind 1-d)
        if arr.dtype.kind not in _FEAT_DTYPE_KINDS:
            raise TypeError(f"features array {name!r} has dtype {arr.dtype}; the store keeps {_FEAT_DTYPE_KINDS!r}")
        nm, dt = name.encode(), arr.dtype.str.encode()
        parts += [struct.pack("<B", len(nm)), nm, struct.pack("<B", len(dt)), dt,
                  struct.pack(f"<B{arr.ndim}Q", arr.ndim, *arr.shape), arr.tobytes()]
    return b"".join(parts)


def unpack_features(data: bytes) -> LocalFeatures:
    """The :class:`LocalFeatures` of :func:`pack_features` output (or of the older fixed layout);
    ValueError when it does not add up."""
    if data[:len(_FEAT_MAGIC)] != _FEAT_MAGIC:
        return _unpack_fixed_features(data)
    arrays, off = {}, len(_FEAT_MAGIC)
    try:
        (count,) = struct.unpack_from("<H", data, off)
        off += 2
        for _ in range(count):
            name = data[off + 1:off + 1 + data[off]].decode()
            off += 1 + data[off]
            dt = np.dtype(data[off + 1:off + 1 + data[off]].decode())
            off += 1 + data[off]
            ndim = data[off]
            shape = struct.unpack_from(f"<{ndim}Q", data, off + 1)
            off += 1 + 8 * ndim
            if dt.kind not in _FEAT_DTYPE_KINDS:
                raise ValueError(f"feature blob array {name!r} has dtype {dt}")
            count_items = int(np.prod(shape, dtype=object)) if ndim else 1
            nb = count_items * dt.itemsize
            if off + nb > len(data):
                raise ValueError(f"feature blob of {len(data)} bytes ends inside its {name}")
            arrays[name] = np.frombuffer(data, dt, count_items, off).reshape(shape).copy()
            off += nb
    except (struct.error, IndexError, UnicodeDecodeError, TypeError) as exc:
        raise ValueError(f"feature blob of {len(data)} bytes is truncated or garbled ({exc})") from None
    if off != len(data):
        raise ValueError(f"feature blob has {len(data) - off} bytes after its arrays")
    try:
        return LocalFeatures.from_arrays(arrays)
    except KeyError as exc:
        raise ValueError(f"feature blob: {exc.args[0]}") from None


def _unpack_fixed_features(data: bytes) -> LocalFeatures:
    """A blob of the fixed layout stores held before :func:`pack_features` wrote named arrays."""
    if len(data) < _FEAT_HEAD.size:
        raise ValueError(f"feature blob of {len(data)} bytes is shorter than its header")
    kind_i, has_d, has_c, n, h, w, *white = _FEAT_HEAD.unpack_from(data)
    if kind_i >= len(FEATURE_KINDS):
        raise ValueError(f"feature blob names kind {kind_i}, known are {FEATURE_KINDS}")
    kind = FEATURE_KINDS[kind_i]
    width, dtype = {"orb": (32, np.uint8), "sift": (128, np.float32)}[kind]
    sizes = [("keypoints", np.float32, (n, 2)), ("descriptors", dtype, (n, width))]
    if has_d:
        sizes.append(("depth", np.float32, (n,)))
    if has_c:
        sizes.append(("colours", np.uint8, (n, 3)))
    out, off = {}, _FEAT_HEAD.size
    for name, dt, shape in sizes:
        nb = int(np.prod(shape)) * np.dtype(dt).itemsize
        if off + nb > len(data):
            raise ValueError(f"feature blob of {len(data)} bytes ends inside its {name}")
        out[name] = np.frombuffer(data, dt, int(np.prod(shape)), off).reshape(shape).copy()
        off += nb
    if off != len(data):
        raise ValueError(f"feature blob has {len(data) - off} bytes after its arrays")
    if has_c:
        out["white"] = np.array(white, np.float32)
    return LocalFeatures(kind=kind, image_size=(h, w), **out)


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


def _rows_of(column: np.ndarray, sorter, ids: np.ndarray) -> np.ndarray:
    """Row of each of ``ids`` (all present) in an id column, through ``sorter`` (None: the column is sorted)."""
    pos = np.searchsorted(column, ids, sorter=sorter)
    return pos if sorter is None else sorter[pos]


class KeyframeDatabase:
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
        self._store = store
        self._indexes: dict[str, DescriptorIndex] = {}
        self._cols = {name: np.full((0, *shape), fill, dtype) for name, (dtype, shape, fill) in _COLUMNS.items()}
        self._n = 0
        # ids strictly increasing / stamps non-decreasing in arrival order (always, for the node's keyframes):
        # lookups by bisection; otherwise by a scan
        self._ids_sorted = True
        self._stamps_sorted = True
        self._n_thumbs = 0
        self._thumb_bytes = 0
        self._feat_bytes = 0
        self._version_counts: dict[int, int] = {}  # model version -> rows at it
        self._reached = 0  # next value of the "reached" column
        self._empty_version = 0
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
        """None when the id column is sorted, else the argsort that sorts it (for :func:`_rows_of`)."""
        return None if self._ids_sorted else np.argsort(self._col("ids"), kind="stable")

    # ------------------------------------------------------------------ basics
    def _key(self, env: str) -> str:
        return env if self.within_environment else ""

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

    def id_at_stamp(self, stamp_ns: int) -> int | None:
        """The keyframe whose image is stamped ``stamp_ns`` (the newest if several), or None."""
        found = self.ids_at_stamps([stamp_ns])
        return found[0]

    def ids_at_stamps(self, stamps_ns) -> list[int | None]:
        """:meth:`id_at_stamp` of each of ``stamps_ns`` (one vectorised lookup for a whole path)."""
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

    def thumbnail_bytes(self) -> int:
        """Bytes of the thumbnails in the store (not in RAM)."""
        return self._thumb_bytes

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

    def feature_bytes(self) -> int:
        return self._feat_bytes

    # ------------------------------------------------------------------ versions
    @property
    def version(self) -> int:
        """The oldest model version among the descriptors (an empty database: the version it was given)."""
        return min(self._version_counts) if self._version_counts else self._empty_version

    @version.setter
    def version(self, value: int) -> None:
        self._empty_version = int(value)

    def versions(self) -> np.ndarray:
        """Model version of each keyframe's descriptor, in :meth:`ids` order."""
        v = self._col("versions")
        return v.copy() if self._ids_sorted else v[np.argsort(self._col("ids"), kind="stable")]

    def version_counts(self) -> dict[int, int]:
        """Model version -> how many descriptors are at it."""
        return dict(sorted(self._version_counts.items()))

    def lag(self, newest: int) -> dict:
        """How far the descriptors are behind model version ``newest``: ``behind`` (keyframes at an
        older version), ``max_age`` and ``mean_age`` (in versions, over all keyframes)."""
        n = self._n
        behind = sum(c for v, c in self._version_counts.items() if v < newest)
        ages = [(newest - v) * c for v, c in self._version_counts.items() if v < newest]
        oldest = self.version if n else newest
        return {"behind": behind, "max_age": max(0, int(newest - oldest)),
                "mean_age": float(sum(ages) / n) if n else 0.0}

    def stalest(self, n: int, below: int) -> list[int]:
        """Up to ``n`` keyframe ids whose descriptors are older than version ``below``: the oldest
        version first, and within one version those that reached it first."""
        out: list[int] = []
        versions, reached, ids = self._col("versions"), self._col("reached"), self._col("ids")
        for v in sorted(self._version_counts):
            need = n - len(out)
            if v >= below or need <= 0:
                break
            rows = np.flatnonzero(versions == v)
            r = reached[rows]
            if len(rows) > 1 and not (np.diff(r) > 0).all():  # some rows re-reached it: not in row order
                if len(rows) > need:
                    keep = np.argpartition(r, need - 1)[:need]
                    rows, r = rows[keep], r[keep]
                rows = rows[np.argsort(r, kind="stable")]
            out += ids[rows[:need]].tolist()
        return out

    def _move_versions(self, rows: np.ndarray, new: int) -> None:
        """Rows ``rows`` (distinct) now hold descriptors of version ``new``, reached in this order."""
        old = self._cols["versions"][rows]
        for v, c in zip(*np.unique(old, return_counts=True)):
            left = self._version_counts[int(v)] - int(c)
            if left:
                self._version_counts[int(v)] = left
            else:
                del self._version_counts[int(v)]
        self._version_counts[new] = self._version_counts.get(new, 0) + len(rows)
        self._cols["versions"][rows] = new
        self._cols["reached"][rows] = np.arange(self._reached, self._reached + len(rows))
        self._reached += len(rows)

    # ------------------------------------------------------------------ add / query
    def make_thumbnail(self, rgb: np.ndarray) -> tuple[bytes, np.ndarray]:
        """(JPEG bytes, decoded image): what is stored, and what re-embedding will see.

        Describing the decoded image rather than the original keeps a keyframe's
        descriptor identical whether it was computed on arrival or re-embedded
        later (JPEG rounding would otherwise shift it).
        """
        data = encode_thumbnail(rgb, self.thumbnail_quality)
        return data, decode_thumbnail(data)

    def add(self, kid: int, stamp_ns: int, env: str, pose, frame_id: str, descriptor: np.ndarray,
            version: int, thumbnail_rgb: np.ndarray | None, thumbnail_jpeg: bytes | None = None) -> None:
        """Insert one keyframe (ids must be new; the index refuses duplicates).

        The thumbnail is given as an image (encoded here) or as ready JPEG bytes
        (from :meth:`make_thumbnail`); it is kept only with ``keep_thumbnails``.
        """
        kid = int(kid)
        p = self._checked(kid, env, frame_id, pose)
        stamp_ns, version = int(stamp_ns), int(version)
        jpeg = None
        if self.keep_thumbnails:
            if thumbnail_jpeg is not None:
                jpeg = bytes(thumbnail_jpeg)
            elif thumbnail_rgb is not None:
                jpeg = encode_thumbnail(thumbnail_rgb, self.thumbnail_quality)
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
        c["versions"][row], c["reached"][row] = version, self._reached
        self._reached += 1
        self._version_counts[version] = self._version_counts.get(version, 0) + 1
        self._n += 1
        if jpeg is not None:
            c["thumbs"][row] = self.store.append(kid, THUMBNAIL, jpeg)
            self._thumb_bytes += len(jpeg)
            self._n_thumbs += 1

    def _checked(self, kid: int, env: str, frame_id: str, pose) -> np.ndarray | None:
        """A new keyframe's validated pose (None: none); ValueError/TypeError naming what is wrong."""
        _check_text("environment name", env, MAX_ENVIRONMENT_BYTES)
        _check_text("frame_id", frame_id, MAX_FRAME_ID_BYTES)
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

    # ------------------------------------------------------------------ re-embedding
    def layout(self) -> dict[str, list[int]]:
        """Index key -> ids in insertion order (a copy)."""
        return {k: index.ids().tolist() for k, index in self._indexes.items()}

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

    def update_descriptors(self, ids, descriptors, version: int) -> int:
        """New descriptors (``descriptors[i]`` for ``ids[i]``) from model ``version``; returns how many
        were taken. A keyframe no longer stored, or already at ``version`` or newer, is skipped."""
        descs = np.asarray(descriptors, dtype=np.float32)
        ids = [int(i) for i in ids]
        if descs.shape != (len(ids), self.dim):
            raise ValueError(f"descriptors have shape {descs.shape}, expected ({len(ids)}, {self.dim})")
        version = int(version)
        c = self._cols
        by_key: dict[str, list[tuple[int, int, int]]] = {}
        for j, kid in enumerate(ids):
            row = self._row(kid)
            if row is None or c["versions"][row] >= version:
                continue
            by_key.setdefault(self._key(self._strings[c["envs"][row]]), []).append((j, row, kid))
        n = 0
        for key, got in by_key.items():
            self._indexes[key].update_descriptors([kid for _, _, kid in got], descs[[j for j, _, _ in got]])
            self._move_versions(np.array([row for _, row, _ in got]), version)
            n += len(got)
        return n

    # ------------------------------------------------------------------ persistence
    def state_arrays(self, extra: dict | None = None) -> dict[str, np.ndarray]:
        """Everything as numpy arrays (np.savez-able, no pickles), blobs by offset into :attr:`store`.

        ``extra``: more named scalars/arrays to store with it (the engine's
        keyframe counter and environment); they come back from :meth:`load`'s
        ``extra`` output. Taking the arrays is quick (column copies and one
        copy of each index's descriptors); the state is these arrays plus the
        store's first ``store_length`` bytes, made durable by
        :meth:`KeyframeStore.persist` before the arrays are written.
        Rows are grouped by index, each in its insertion order.
        """
        n = self._n
        sorter = self._sorter()
        parts = [(key, index.ids(), index.descriptors()) for key, index in self._indexes.items()]
        if len(parts) == 1 and sorter is None:
            rows = np.arange(n)  # the index holds every row in arrival order
        else:
            rows = np.concatenate([_rows_of(self._col("ids"), sorter, ids) for _, ids, _ in parts] or
                                  [np.empty(0, np.int64)])
        if len(rows) != n:
            raise RuntimeError(f"keyframe database: the indexes hold {len(rows)} rows, the records {n}")
        strings, at = list(self._strings), dict(self._string_at)
        keys = np.empty(n, np.int32)
        start = 0
        for key, ids, _ in parts:
            if key not in at:  # "" of a global index, when no keyframe names it
                at[key] = len(strings)
                strings.append(key)
            keys[start:start + len(ids)] = at[key]
            start += len(ids)
        table = _encode_strings(strings)
        descs = [d for _, _, d in parts]
        c = {name: self._col(name)[rows] for name in ("ids", "stamps_ns", "envs", "frames", "poses", "versions",
                                                        "thumbs", "feats")}
        out = {f"extra_{k}": np.asarray(v) for k, v in (extra or {}).items()}
        return out | table | {
            "format": np.array(_FORMAT),
            "dim": np.array(self.dim),
            "version": np.array(self.version),
            "ids": c["ids"],
            "stamps_ns": c["stamps_ns"],
            "envs": c["envs"],
            "keys": keys,
            "frame_ids": c["frames"],
            "poses": c["poses"],
            "model_versions": c["versions"],
            "descriptors": (descs[0] if len(descs) == 1 else np.concatenate(descs) if descs
                            else np.empty((0, self.dim), np.float32)),
            "thumb_offsets": c["thumbs"],
            "feat_offsets": c["feats"],
            "store_id": np.array(self.store.id),
            "store_length": np.array(self.store.length, dtype=np.int64),
            "thumb_bytes": np.array(self._thumb_bytes, dtype=np.int64),
            "feat_bytes": np.array(self._feat_bytes, dtype=np.int64),
        }

    def persist_store(self, state_path, length: int) -> KeyframeStore:
        """Make the store durable as ``state_path``'s (:meth:`KeyframeStore.persist`); the store to record."""
        return self.store.persist(state_path, int(length))

    def continue_in(self, store: KeyframeStore, length: int) -> None:
        """After a :meth:`persist_store` copy taken at ``length``: append what came since and keep using the copy."""
        if store is self._store:
            return
        store.catch_up(self.store, int(length))
        old, self._store = self._store, store
        if old is not None and old.path is None:
            old.close()  # a temporary: nothing else refers to it

    @staticmethod
    def write_arrays(path, arrays: dict[str, np.ndarray]) -> None:
        """Atomically write named arrays as an .npz file (the form :meth:`load` reads besides node states)."""
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())

    def save(self, path, extra: dict | None = None) -> None:
        """The database alone as an ``.npz`` at ``path`` plus its store beside it (all or nothing, as a node state)."""
        arrays = self.state_arrays(extra)
        length = int(arrays["store_length"])
        store = self.persist_store(path, length)
        arrays["store_id"] = np.array(store.id)
        self.write_arrays(path, arrays)
        self.continue_in(store, length)
        remove_unreferenced(path, store.id)

    @classmethod
    def load(cls, path, within_environment: bool = True, thumbnail_quality: int = 90,
             keep_thumbnails: bool = True) -> tuple["KeyframeDatabase", dict]:
        """(database, extra) from a node state file (its ``database`` section) or an
        ``.npz`` written by :meth:`save`; ValueError naming the problem on a bad file."""
        if is_checkpoint(path):
            state = load_checkpoint(path)
            arrays = state.get("database") if isinstance(state, dict) else None
            if not isinstance(arrays, dict):
                raise ValueError(f"{path} holds no keyframe database (a learner checkpoint only?)")
        else:
            try:
                with np.load(path, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
            except FileNotFoundError:
                raise
            except Exception as exc:  # zip/npy errors come in many types
                raise ValueError(f"keyframe database {path} is unreadable: {exc}") from None
        return cls.from_arrays(arrays, str(path), within_environment, thumbnail_quality, keep_thumbnails,
                               state_path=path)

    @classmethod
    def from_arrays(cls, a: dict, source: str = "arrays", within_environment: bool = True,
                    thumbnail_quality: int = 90, keep_thumbnails: bool = True,
                    state_path=None, store: KeyframeStore | None = None) -> tuple["KeyframeDatabase", dict]:
        """(database, extra) from :meth:`state_arrays` output (this format or an older one).

        Format 3 needs ``state_path``, the file the arrays were read from (its
        store lies beside it, opened as the state committed it), or the open
        ``store`` itself. Older formats carry their blobs; they are copied into
        a temporary store.

        Every row is checked as :meth:`add` checks a new keyframe, column by
        column rather than row by row: ids unique uint64, strings within their
        limits (each distinct string once), poses either absent (all NaN) or
        what :func:`~airloop_core.geometry.as_pose` accepts (a row it would
        change or refuse goes through it, so its rule and messages stay the
        one home), descriptors through the index's own checks. A ValueError
        names the file and the first bad keyframe.
        """
        path = source
        need = {"format", "dim", "version", "ids", "stamps_ns", "envs", "frame_ids", "poses",
                "model_versions", "descriptors"}
        if not need <= set(a):
            raise ValueError(f"keyframe database {path} lacks {sorted(need - set(a))}")
        fmt = int(a["format"])
        if fmt not in _READABLE:
            raise ValueError(f"keyframe database {path} has format {fmt}, expected one of {list(_READABLE)}")
        if fmt >= 3:
            blob_keys = {"thumb_offsets", "feat_offsets", "store_id", "store_length"}
            if not blob_keys <= set(a):
                raise ValueError(f"keyframe database {path} lacks {sorted(blob_keys - set(a))}")
        elif ("thumb_lengths" in a) != ("thumb_data" in a):
            raise ValueError(f"keyframe database {path} has only one of thumb_lengths / thumb_data")
        a = dict(a, descriptors=np.asarray(a["descriptors"]))  # a node state holds them as a tensor (write_state)
        ids = np.asarray(a["ids"])
        n = len(ids)
        columns = ("stamps_ns", "envs", "frame_ids", "poses", "model_versions", "descriptors") + \
            (("thumb_offsets", "feat_offsets") if fmt >= 3 else ("thumb_lengths",) if "thumb_lengths" in a else ())
        for k in columns:
            if len(a[k]) != n:
                raise ValueError(f"keyframe database {path}: {k} has {len(a[k])} rows, ids has {n}")
        for k in ("ids", "stamps_ns", "model_versions"):
            col = np.asarray(a[k])
            if col.ndim != 1 or (n and col.dtype.kind not in "iu"):
                raise ValueError(f"keyframe database {path}: {k} must be a 1-D integer column, "
                                 f"got {col.dtype} of shape {col.shape}")
        if n and ids.dtype.kind == "i" and ids.min() < 0:
            raise ValueError(f"keyframe database {path}: keyframe id {int(ids.min())} is not a uint64")
        ids = ids.astype(np.uint64)
        # Ids grow with time, so id order is insertion order whatever the index layout was.
        order = np.argsort(ids, kind="stable")
        sorted_ids = ids[order]
        dup = np.flatnonzero(sorted_ids[1:] == sorted_ids[:-1])
        if len(dup):
            kid = int(sorted_ids[dup[0]])
            raise ValueError(f"keyframe database {path}: keyframe {kid}: keyframe {kid} is already in the database")
        table, envs, frames = _loaded_strings(a, fmt, n, path)
        envs, frames = envs[order], frames[order]  # from here on, rows in id order
        sizes = np.array([len(s.encode("utf-8", "surrogatepass")) for s in table], np.int64)
        for what, idx, limit in (("environment name", envs, MAX_ENVIRONMENT_BYTES),
                                 ("frame_id", frames, MAX_FRAME_ID_BYTES)):
            over = np.flatnonzero(sizes[idx] > limit) if n else ()
            if len(over):
                raise ValueError(f"keyframe database {path}: keyframe {int(sorted_ids[over[0]])}: {what} is "
                                 f"{int(sizes[idx[over[0]]])} bytes (UTF-8); the limit is {limit}")
        poses = _loaded_poses(np.asarray(a["poses"]), n, sorted_ids, order, path)
        if fmt >= 3:
            length, sid = int(a["store_length"]), str(np.asarray(a["store_id"]))
            for k in ("thumb_offsets", "feat_offsets"):
                off = np.asarray(a[k])
                if n and (off.dtype.kind != "i" or off.max() >= length or off.min() < -1):
                    raise ValueError(f"keyframe database {path}: {k} point outside its store ({length} bytes)")
            if store is not None:
                if store.id != sid or store.length < length:
                    raise ValueError(f"keyframe database {path} refers to store {sid} of {length} bytes, "
                                     f"given {store.id} of {store.length}")
            elif state_path is not None and (length > HEADER_BYTES or store_name(state_path, sid).exists()):
                store = KeyframeStore.open(state_path, sid, length)
            elif state_path is not None:
                store = None  # nothing was committed to it (no blobs): a store of its own comes with the first
            else:
                raise ValueError(f"keyframe database {path}: format 3 keeps its blobs in a store beside its "
                                 "file; from_arrays needs state_path or store")
        else:
            store = None
        db = cls(int(a["dim"]), within_environment, thumbnail_quality, keep_thumbnails, store=store)
        if fmt < 3 and "thumb_data" in a and int(a["thumb_lengths"].sum()) != len(a["thumb_data"]):
            raise ValueError(f"keyframe database {path}: thumbnail data is truncated")
        # the columns, rows in id order; the strings re-interned (a crafted table may repeat one)
        remap = np.array([db._intern(s) for s in table], np.int32)
        db._grow(n)
        db._n = n
        c = db._cols
        for name, (_, _, fill) in _COLUMNS.items():
            c[name][:n] = fill  # every column written (the blob offsets below only where there are blobs)
        c["ids"][:n] = sorted_ids
        c["stamps_ns"][:n] = np.asarray(a["stamps_ns"])[order]
        c["envs"][:n] = remap[envs] if n else 0
        c["frames"][:n] = remap[frames] if n else 0
        c["poses"][:n] = poses
        c["versions"][:n] = np.asarray(a["model_versions"])[order]
        c["reached"][:n] = np.arange(n)  # in id order, as they arrived
        db._reached = n
        db._stamps_sorted = bool((np.diff(c["stamps_ns"][:n]) >= 0).all())
        db._version_counts = {int(v): int(k) for v, k in zip(*np.unique(c["versions"][:n], return_counts=True))}
        # one index per key, its rows in id order, added in one call
        key_at: dict[str, int] = {}
        key_of = np.array([key_at.setdefault(db._key(s), len(key_at)) for s in db._strings], np.int64)
        key_of = key_of[c["envs"][:n]]
        key_names = list(key_at)
        identity = bool((order == np.arange(n)).all())
        descriptors = a["descriptors"]
        firsts, kinds = np.unique(key_of, return_index=True)[::-1] if n else ((), ())
        for i in kinds[np.argsort(firsts)] if n else ():  # indexes made in the order their keys first appear
            key = key_names[int(i)]
            rows = np.flatnonzero(key_of == i)  # rows of the id-ordered columns
            whole = len(rows) == n and identity  # the saved rows as they are (one index, saved in id order)
            try:
                db._index(key).add(sorted_ids[rows], descriptors if whole else np.asarray(descriptors)[order[rows]],
                                   c["stamps_ns"][rows] * 1e-9)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"keyframe database {path}: descriptors of index {key!r}: {exc}") from None
        if fmt >= 3:
            db._attach_blobs(a, order)
        else:
            db._import_blobs(a, order, path)
        db.version = int(a["version"])
        extra = {k[len("extra_"):]: (v.item() if v.ndim == 0 else v) for k, v in a.items() if k.startswith("extra_")}
        return db, extra

    def _attach_blobs(self, a: dict, order: np.ndarray) -> None:
        """Format 3: offsets into the store (checked lazily, record by record, when read)."""
        n = self._n
        if self.keep_thumbnails:
            self._cols["thumbs"][:n] = np.asarray(a["thumb_offsets"])[order]
            self._n_thumbs = int((self._cols["thumbs"][:n] >= 0).sum())
        self._cols["feats"][:n] = np.asarray(a["feat_offsets"])[order]
        self._thumb_bytes = int(a.get("thumb_bytes", 0)) if self.keep_thumbnails else 0
        self._feat_bytes = int(a.get("feat_bytes", 0))

    def _import_blobs(self, a: dict, order: np.ndarray, path: str) -> None:
        """Formats 1-2: thumbnails and features held in the arrays, copied into the store."""
        if self.keep_thumbnails and "thumb_lengths" in a:
            lengths = np.asarray(a["thumb_lengths"])
            offsets = np.concatenate([[0], np.cumsum(lengths)])
            data = a["thumb_data"].tobytes()
            for row, i in enumerate(order.tolist()):
                if lengths[i] > 0:
                    jpeg = data[offsets[i]:offsets[i + 1]]
                    self._cols["thumbs"][row] = self.store.append(int(self._cols["ids"][row]), THUMBNAIL, jpeg)
                    self._thumb_bytes += len(jpeg)
                    self._n_thumbs += 1
        for kid, f in _read_feature_arrays(a, a["ids"], path):
            self.set_features(kid, f)


def _encode_strings(values: list[str]) -> dict[str, np.ndarray]:
    """Distinct strings (in this order) as the saved table: UTF-8 bytes + offsets."""
    blobs = [v.encode("utf-8", "surrogatepass") for v in values]
    offsets = np.zeros(len(blobs) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(b) for b in blobs], dtype=np.int64)
    return {"str_offsets": offsets, "str_data": np.frombuffer(b"".join(blobs), dtype=np.uint8)}


def _loaded_strings(a: dict, fmt: int, n: int, path: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(string table, each row's environment index, each row's frame id index) of saved arrays."""
    if fmt == 1:  # fixed-width np.str_ columns
        table: list[str] = []
        cols = []
        for k in ("envs", "frame_ids"):
            uniq, inv = np.unique(np.asarray(a[k]).astype(str), return_inverse=True)
            cols.append(inv.reshape(-1).astype(np.int64) + len(table))
            table += [str(s) for s in uniq]
        return table, cols[0], cols[1]
    if not {"str_offsets", "str_data"} <= set(a):
        raise ValueError(f"keyframe database {path} lacks its string table")
    table = _read_string_table(a, path)
    cols = []
    for k in ("envs", "frame_ids"):
        idx = np.asarray(a[k])
        if idx.ndim != 1 or (n and (idx.dtype.kind not in "iu" or idx.min() < 0 or idx.max() >= len(table))):
            raise ValueError(f"keyframe database {path}: {k} indexes outside its string table")
        cols.append(idx.astype(np.int64))
    return table, cols[0], cols[1]


def _loaded_poses(poses: np.ndarray, n: int, sorted_ids: np.ndarray, order: np.ndarray, path: str) -> np.ndarray:
    """Saved poses in id order: all-NaN rows (no pose) kept, the others as :func:`as_pose` returns them."""
    if poses.shape != (n, 7) or (n and poses.dtype.kind not in "fiu"):
        raise ValueError(f"keyframe database {path}: poses must be ({n}, 7) numbers, got {poses.dtype} "
                         f"of shape {poses.shape}")
    p = poses.astype(np.float64)[order]
    absent = np.isnan(p).all(axis=1)
    norms = np.sqrt(np.einsum("ij,ij->i", p[:, 3:], p[:, 3:]))
    # as_pose returns a finite pose with |q| within its 1e-9 of 1 unchanged; half that margin keeps rounding
    # of this norm from deciding a borderline row: those, and every row it would change or refuse, go through it
    fine = np.isfinite(p).all(axis=1) & (np.abs(norms - 1.0) <= 0.5e-9)
    for row in np.flatnonzero(~(fine | absent)).tolist():
        kid = int(sorted_ids[row])
        try:
            p[row] = as_pose(p[row], f"keyframe {kid} pose")
        except (TypeError, ValueError) as exc:
            raise ValueError(f"keyframe database {path}: keyframe {kid}: {exc}") from None
    p[absent] = np.nan
    return p


def _read_feature_arrays(a: dict, ids: np.ndarray, path: str):
    """(keyframe id, LocalFeatures) of a format-2 state's ``feat_*`` arrays (none before verification)."""
    if "feat_counts" not in a:
        return
    need = ["feat_kind", "feat_image_size", "feat_has_depth", "feat_has_colour", "feat_white", "feat_keypoints",
            "feat_descriptors", "feat_depth", "feat_colours"]
    missing = [k for k in need if k not in a]
    if missing:
        raise ValueError(f"keyframe database {path}: features lack {missing}")
    counts = np.asarray(a["feat_counts"])
    n = len(ids)
    for k in ("feat_counts", "feat_image_size", "feat_has_depth", "feat_has_colour", "feat_white"):
        if len(a[k]) != n:
            raise ValueError(f"keyframe database {path}: {k} has {len(a[k])} rows, ids has {n}")
    total = int(counts[counts > 0].sum())
    for k in ("feat_keypoints", "feat_descriptors", "feat_depth", "feat_colours"):
        if len(a[k]) != total:
            raise ValueError(f"keyframe database {path}: {k} has {len(a[k])} rows, the counts add up to {total}")
    kind = str(np.asarray(a["feat_kind"]))
    start = 0
    for i, c in enumerate(counts.tolist()):
        if c < 0:
            continue
        sl = slice(start, start + c)
        start += c
        try:
            f = LocalFeatures(kind=kind, keypoints=np.asarray(a["feat_keypoints"][sl]),
                              descriptors=np.asarray(a["feat_descriptors"][sl]),
                              image_size=tuple(int(v) for v in a["feat_image_size"][i]),
                              depth=np.asarray(a["feat_depth"][sl]) if a["feat_has_depth"][i] else None,
                              colours=np.asarray(a["feat_colours"][sl]) if a["feat_has_colour"][i] else None,
                              white=np.asarray(a["feat_white"][i]) if a["feat_has_colour"][i] else None)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"keyframe database {path}: features of keyframe {int(ids[i])}: {exc}") from None
        yield int(ids[i]), f
