"""The node's keyframe database: descriptors for retrieval, the rest on disk.

Per keyframe it keeps id, stamp, environment, pose (or NaN), the camera frame
id and the model version of its descriptor in RAM, beside the descriptor
indexes; its JPEG thumbnail (at the model's input size, so the descriptor can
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
:mod:`airloop_ros.trainer`); format 3 holds, per keyframe, the offsets of its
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

__all__ = ["KeyframeRecord", "KeyframeDatabase", "MAX_ENVIRONMENT_BYTES", "MAX_FRAME_ID_BYTES", "text_too_long"]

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


def _check_text(what: str, value: str, limit: int) -> str:
    if not isinstance(value, str):
        raise TypeError(f"{what} must be a str, got {type(value).__name__}")
    n = text_too_long(value, limit)
    if n is not None:
        raise ValueError(f"{what} is {n}{'+' if len(value) > 4 * limit else ''} bytes (UTF-8); the limit is {limit}")
    return value


def _string_table(values: list[str]) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Distinct strings as UTF-8 bytes + offsets, and each string's index."""
    index: dict[str, int] = {}
    for v in values:
        index.setdefault(v, len(index))
    blobs = [v.encode("utf-8", "surrogatepass") for v in index]
    offsets = np.zeros(len(blobs) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(b) for b in blobs], dtype=np.int64)
    return {"str_offsets": offsets, "str_data": np.frombuffer(b"".join(blobs), dtype=np.uint8)}, index


def _read_string_table(a: dict, source: str) -> list[str]:
    off, data = a["str_offsets"], a["str_data"]
    if off.ndim != 1 or len(off) < 1 or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != len(data):
        raise ValueError(f"keyframe database {source}: string table offsets are inconsistent")
    raw = data.tobytes()
    try:
        return [raw[off[i]:off[i + 1]].decode("utf-8", "surrogatepass") for i in range(len(off) - 1)]
    except UnicodeDecodeError as exc:
        raise ValueError(f"keyframe database {source}: string table is not UTF-8 ({exc})") from None


# Verification features as one blob: a fixed header, then the arrays' bytes.
_FEAT_HEAD = struct.Struct("<BBBxIII3f")  # kind, has_depth, has_colour, n, height, width, white


def pack_features(f: LocalFeatures) -> bytes:
    """``f`` as bytes for the store (:func:`unpack_features` restores it bit for bit)."""
    white = f.white if f.white is not None else np.zeros(3, np.float32)
    h, w = f.image_size
    parts = [_FEAT_HEAD.pack(FEATURE_KINDS.index(f.kind), f.depth is not None, f.colours is not None, len(f), h, w,
                             *(float(v) for v in white)),
             np.ascontiguousarray(f.keypoints).tobytes(), np.ascontiguousarray(f.descriptors).tobytes()]
    if f.depth is not None:
        parts.append(np.ascontiguousarray(f.depth).tobytes())
    if f.colours is not None:
        parts.append(np.ascontiguousarray(f.colours).tobytes())
    return b"".join(parts)


def unpack_features(data: bytes) -> LocalFeatures:
    """The :class:`LocalFeatures` of :func:`pack_features` output; ValueError when it does not add up."""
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


@dataclass(frozen=True, slots=True)  # one per keyframe in RAM: no per-instance __dict__
class KeyframeRecord:
    id: int
    stamp_ns: int  # the image header stamp exactly (outputs copy it)
    stamp: float
    env: str
    pose: np.ndarray | None
    frame_id: str
    version: int  # model version of the keyframe's descriptor (when the record was taken)


class KeyframeDatabase:
    """Keyframes for retrieval (see module docstring). ``store``: where blobs go (default: a temporary one)."""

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
        # index key -> keyframe ids in that index's insertion order
        self._order: dict[str, list[int]] = {}
        self._records: dict[int, KeyframeRecord] = {}
        self._by_stamp: dict[int, int] = {}  # image stamp (ns) -> keyframe id (the newest at that stamp)
        self._thumb_at: dict[int, int] = {}  # keyframe id -> store offset of its thumbnail
        self._feat_at: dict[int, int] = {}  # keyframe id -> store offset of its verification features
        self._thumb_bytes = 0
        self._feat_bytes = 0
        # model version -> {keyframe id: None} (insertion-ordered): who is how stale, without a scan
        self._by_version: dict[int, dict[int, None]] = {}
        self._empty_version = 0
        self._strings: dict[str, str] = {}  # environments and frame ids, one object each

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
        return len(self._records)

    def __contains__(self, kid: int) -> bool:
        return int(kid) in self._records

    def record(self, kid: int) -> KeyframeRecord:
        try:
            return self._records[int(kid)]
        except KeyError:
            raise KeyError(f"keyframe {kid} is not in the database") from None

    def id_at_stamp(self, stamp_ns: int) -> int | None:
        """The keyframe whose image is stamped ``stamp_ns`` (the newest if several), or None."""
        return self._by_stamp.get(int(stamp_ns))

    def ids(self) -> list[int]:
        """Every keyframe id, ascending (= insertion order)."""
        return sorted(self._records)

    def thumbnail_bytes(self) -> int:
        """Bytes of the thumbnails in the store (not in RAM)."""
        return self._thumb_bytes

    def set_features(self, kid: int, features: LocalFeatures) -> None:
        """Keep a stored keyframe's verification features (KeyError for an unknown keyframe)."""
        if int(kid) not in self._records:
            raise KeyError(f"keyframe {kid} is not in the database")
        if not isinstance(features, LocalFeatures):
            raise TypeError(f"features must be LocalFeatures, got {type(features).__name__}")
        blob = pack_features(features)
        self._feat_at[int(kid)] = self.store.append(int(kid), FEATURES, blob)
        self._feat_bytes += len(blob)

    def features(self, kid: int) -> LocalFeatures | None:
        """The keyframe's verification features (read from the store), None when it has none."""
        off = self._feat_at.get(int(kid))
        if off is None:
            return None
        return unpack_features(self.store.read(off, int(kid), FEATURES))

    def feature_bytes(self) -> int:
        return self._feat_bytes

    # ------------------------------------------------------------------ versions
    @property
    def version(self) -> int:
        """The oldest model version among the descriptors (an empty database: the version it was given)."""
        return min(self._by_version) if self._by_version else self._empty_version

    @version.setter
    def version(self, value: int) -> None:
        self._empty_version = int(value)

    def versions(self) -> np.ndarray:
        """Model version of each keyframe's descriptor, in :meth:`ids` order."""
        return np.array([self._records[k].version for k in self.ids()], dtype=np.int64)

    def version_counts(self) -> dict[int, int]:
        """Model version -> how many descriptors are at it."""
        return {v: len(ks) for v, ks in sorted(self._by_version.items())}

    def lag(self, newest: int) -> dict:
        """How far the descriptors are behind model version ``newest``: ``behind`` (keyframes at an
        older version), ``max_age`` and ``mean_age`` (in versions, over all keyframes)."""
        n = len(self._records)
        behind = sum(len(ks) for v, ks in self._by_version.items() if v < newest)
        ages = [(newest - v) * len(ks) for v, ks in self._by_version.items() if v < newest]
        oldest = self.version if n else newest
        return {"behind": behind, "max_age": max(0, int(newest - oldest)),
                "mean_age": float(sum(ages) / n) if n else 0.0}

    def stalest(self, n: int, below: int) -> list[int]:
        """Up to ``n`` keyframe ids whose descriptors are older than version ``below``: the oldest
        version first, and within one version those that reached it first."""
        out: list[int] = []
        for v in sorted(self._by_version):
            if v >= below or len(out) >= n:
                break
            for kid in self._by_version[v]:
                out.append(kid)
                if len(out) >= n:
                    break
        return out

    def _set_version(self, kid: int, old: int | None, new: int) -> None:
        if old is not None:
            bucket = self._by_version[old]
            del bucket[kid]
            if not bucket:
                del self._by_version[old]
        self._by_version.setdefault(new, {})[kid] = None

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
        jpeg = None
        if self.keep_thumbnails:
            if thumbnail_jpeg is not None:
                jpeg = bytes(thumbnail_jpeg)
            elif thumbnail_rgb is not None:
                jpeg = encode_thumbnail(thumbnail_rgb, self.thumbnail_quality)
        key = self._key(env)
        self._index(key).add([kid], np.asarray(descriptor, dtype=np.float32)[None], [int(stamp_ns) * 1e-9])
        self._place(kid, key)
        self._record(kid, stamp_ns, env, p, frame_id, version)
        if jpeg is not None:
            self._thumb_at[kid] = self.store.append(kid, THUMBNAIL, jpeg)
            self._thumb_bytes += len(jpeg)

    def _checked(self, kid: int, env: str, frame_id: str, pose) -> np.ndarray | None:
        """A new keyframe's validated pose (None: none); ValueError/TypeError naming what is wrong."""
        _check_text("environment name", env, MAX_ENVIRONMENT_BYTES)
        _check_text("frame_id", frame_id, MAX_FRAME_ID_BYTES)
        if kid in self._records:
            raise ValueError(f"keyframe {kid} is already in the database")
        return None if pose is None else as_pose(pose, f"keyframe {kid} pose")

    def _index(self, key: str) -> DescriptorIndex:
        index = self._indexes.get(key)
        if index is None:
            index = self._indexes[key] = DescriptorIndex(self.dim, exact=True)
            self._order[key] = []
        return index

    def _place(self, kid: int, key: str) -> None:
        self._order[key].append(kid)

    def _record(self, kid: int, stamp_ns: int, env: str, pose, frame_id: str, version: int) -> None:
        # one string object per distinct value (each message brings its own copy of the same frame id)
        env, frame_id = self._strings.setdefault(str(env), str(env)), self._strings.setdefault(str(frame_id),
                                                                                               str(frame_id))
        self._records[kid] = KeyframeRecord(kid, int(stamp_ns), int(stamp_ns) * 1e-9, env, pose, frame_id,
                                            int(version))
        self._set_version(kid, None, int(version))
        self._by_stamp[int(stamp_ns)] = kid

    def query(self, descriptor, env: str, stamp: float, k: int, min_similarity: float,
              exclude_recent_s: float, exclude_recent_n: int) -> list[Match]:
        """Best matches of ``descriptor`` among earlier keyframes (see DescriptorIndex.query)."""
        index = self._indexes.get(self._key(env))
        if index is None or len(index) == 0:
            return []
        return index.query(np.asarray(descriptor, dtype=np.float32), k=k, min_similarity=min_similarity,
                           exclude_recent_s=exclude_recent_s, exclude_recent_n=exclude_recent_n,
                           now_stamp=float(stamp))

    # ------------------------------------------------------------------ re-embedding
    def layout(self) -> dict[str, list[int]]:
        """Index key -> ids in insertion order (a copy)."""
        return {k: list(v) for k, v in self._order.items()}

    def thumbnail_refs(self, ids) -> list[tuple[int, int]]:
        """(keyframe id, store offset) of each thumbnail: read them with :meth:`read_thumbnails` outside the
        caller's lock (the store is append-only). KeyError when one was not kept."""
        missing = [int(i) for i in ids if int(i) not in self._thumb_at]
        if missing:
            raise KeyError(f"no thumbnail stored for keyframes {missing[:5]} (keep_thumbnails off?)")
        return [(int(i), self._thumb_at[int(i)]) for i in ids]

    def read_thumbnails(self, refs: list[tuple[int, int]]) -> np.ndarray:
        """Decoded thumbnails (n, h, w, 3) at :meth:`thumbnail_refs`."""
        store = self.store
        return np.stack([decode_thumbnail(store.read(off, kid, THUMBNAIL)) for kid, off in refs])

    def thumbnails(self, ids) -> np.ndarray:
        """Decoded thumbnails (n, h, w, 3) of ``ids``; KeyError when one was not kept."""
        return self.read_thumbnails(self.thumbnail_refs(ids))

    def can_reembed(self) -> bool:
        return len(self._thumb_at) == len(self._records)

    def update_descriptors(self, ids, descriptors, version: int) -> int:
        """New descriptors (``descriptors[i]`` for ``ids[i]``) from model ``version``; returns how many
        were taken. A keyframe no longer stored, or already at ``version`` or newer, is skipped."""
        descs = np.asarray(descriptors, dtype=np.float32)
        ids = [int(i) for i in ids]
        if descs.shape != (len(ids), self.dim):
            raise ValueError(f"descriptors have shape {descs.shape}, expected ({len(ids)}, {self.dim})")
        version = int(version)
        by_key: dict[str, list[tuple[int, int]]] = {}
        for row, kid in enumerate(ids):
            r = self._records.get(kid)
            if r is None or r.version >= version:
                continue
            by_key.setdefault(self._key(r.env), []).append((row, kid))
        n = 0
        for key, rows in by_key.items():
            self._indexes[key].update_descriptors([kid for _, kid in rows], descs[[row for row, _ in rows]])
            for _, kid in rows:
                r = self._records[kid]
                self._records[kid] = KeyframeRecord(r.id, r.stamp_ns, r.stamp, r.env, r.pose, r.frame_id, version)
                self._set_version(kid, r.version, version)
            n += len(rows)
        return n

    # ------------------------------------------------------------------ persistence
    def state_arrays(self, extra: dict | None = None) -> dict[str, np.ndarray]:
        """Everything as numpy arrays (np.savez-able, no pickles), blobs by offset into :attr:`store`.

        ``extra``: more named scalars/arrays to store with it (the engine's
        keyframe counter and environment); they come back from :meth:`load`'s
        ``extra`` output. Taking the arrays is quick (copies); the state is
        these arrays plus the store's first ``store_length`` bytes, made durable
        by :meth:`KeyframeStore.persist` before the arrays are written.
        """
        ids, stamps, envs, poses, frames, versions, keys = [], [], [], [], [], [], []
        descs = []
        for key, order in self._order.items():
            d = self._indexes[key].descriptors()
            for row, kid in enumerate(order):
                r = self._records[kid]
                ids.append(kid)
                stamps.append(r.stamp_ns)
                envs.append(r.env)
                poses.append(r.pose if r.pose is not None else np.full(7, np.nan))
                frames.append(r.frame_id)
                versions.append(r.version)
                keys.append(key)
            descs.append(d)
        table, where = _string_table(envs + keys + frames)
        out = {f"extra_{k}": np.asarray(v) for k, v in (extra or {}).items()}
        return out | table | {
            "format": np.array(_FORMAT),
            "dim": np.array(self.dim),
            "version": np.array(self.version),
            "ids": np.array(ids, dtype=np.uint64),
            "stamps_ns": np.array(stamps, dtype=np.int64),
            "envs": np.array([where[e] for e in envs], dtype=np.int32),
            "keys": np.array([where[k] for k in keys], dtype=np.int32),
            "frame_ids": np.array([where[f] for f in frames], dtype=np.int32),
            "poses": np.array(poses, dtype=np.float64).reshape(-1, 7),
            "model_versions": np.array(versions, dtype=np.int64),
            "descriptors": (np.concatenate(descs) if descs else np.empty((0, self.dim))).astype(np.float32),
            "thumb_offsets": np.array([self._thumb_at.get(k, -1) for k in ids], dtype=np.int64),
            "feat_offsets": np.array([self._feat_at.get(k, -1) for k in ids], dtype=np.int64),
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
        n = len(a["ids"])
        columns = ("stamps_ns", "envs", "frame_ids", "poses", "model_versions", "descriptors") + \
            (("thumb_offsets", "feat_offsets") if fmt >= 3 else ("thumb_lengths",) if "thumb_lengths" in a else ())
        for k in columns:
            if len(a[k]) != n:
                raise ValueError(f"keyframe database {path}: {k} has {len(a[k])} rows, ids has {n}")
        if fmt == 1:
            envs, frames = [str(e) for e in a["envs"]], [str(f) for f in a["frame_ids"]]
        else:
            if not {"str_offsets", "str_data"} <= set(a):
                raise ValueError(f"keyframe database {path} lacks its string table")
            table = _read_string_table(a, path)
            for k in ("envs", "frame_ids"):
                idx = a[k]
                if idx.dtype.kind not in "iu" or (n and (idx.min() < 0 or idx.max() >= len(table))):
                    raise ValueError(f"keyframe database {path}: {k} indexes outside its string table")
            envs = [table[i] for i in a["envs"]]
            frames = [table[i] for i in a["frame_ids"]]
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
        # Ids grow with time, so id order is insertion order whatever the index layout was.
        order = np.argsort(a["ids"], kind="stable")
        ids, stamps_ns, poses = np.asarray(a["ids"]), np.asarray(a["stamps_ns"]), np.asarray(a["poses"])
        versions = np.asarray(a["model_versions"])
        rows: dict[str, list[int]] = {}  # index key -> rows, added to each index in one call
        for i in order.tolist():
            kid = int(ids[i])
            try:
                pose = db._checked(kid, envs[i], frames[i], None if np.isnan(poses[i]).any() else poses[i])
            except (TypeError, ValueError) as exc:
                raise ValueError(f"keyframe database {path}: keyframe {kid}: {exc}") from None
            db._record(kid, int(stamps_ns[i]), envs[i], pose, frames[i], int(versions[i]))
            rows.setdefault(db._key(envs[i]), []).append(i)
        for key, rs in rows.items():
            try:
                db._index(key).add(ids[rs], np.asarray(a["descriptors"][rs], np.float32), stamps_ns[rs] * 1e-9)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"keyframe database {path}: descriptors of index {key!r}: {exc}") from None
            for i in rs:
                db._place(int(ids[i]), key)
        if fmt >= 3:
            db._attach_blobs(a, order)
        else:
            db._import_blobs(a, order, path)
        db.version = int(a["version"])
        extra = {k[len("extra_"):]: (v.item() if v.ndim == 0 else v) for k, v in a.items() if k.startswith("extra_")}
        return db, extra

    def _attach_blobs(self, a: dict, order) -> None:
        """Format 3: offsets into the store (checked lazily, record by record, when read)."""
        ids, th, ft = a["ids"], a["thumb_offsets"], a["feat_offsets"]
        for i in order:
            kid = int(ids[i])
            if th[i] >= 0 and self.keep_thumbnails:
                self._thumb_at[kid] = int(th[i])
            if ft[i] >= 0:
                self._feat_at[kid] = int(ft[i])
        self._thumb_bytes = int(a.get("thumb_bytes", 0)) if self.keep_thumbnails else 0
        self._feat_bytes = int(a.get("feat_bytes", 0))

    def _import_blobs(self, a: dict, order, path: str) -> None:
        """Formats 1-2: thumbnails and features held in the arrays, copied into the store."""
        if "thumb_lengths" not in a:
            order = ()  # a state without thumbnails
        else:
            offsets = np.concatenate([[0], np.cumsum(a["thumb_lengths"])])
            data = a["thumb_data"].tobytes()
        for i in order:
            kid = int(a["ids"][i])
            if self.keep_thumbnails and a["thumb_lengths"][i] > 0:
                jpeg = data[offsets[i]:offsets[i + 1]]
                self._thumb_at[kid] = self.store.append(kid, THUMBNAIL, jpeg)
                self._thumb_bytes += len(jpeg)
        for kid, f in _read_feature_arrays(a, a["ids"], path):
            self.set_features(kid, f)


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
