"""The keyframe database's saved form: named numpy arrays, and the ``.npz`` file of them.

:meth:`DatabaseState.state_arrays` is a flat dict of named numpy
arrays, the section of a node state file the database owns (see
:mod:`airloop_ros.pipeline.training.state_file`); format 3 holds, per keyframe, the offsets of its
thumbnail and features in the store (-1: none) and the store's id and
committed length (``store_id``, ``store_length``): the state is that file and
its store together. Formats 1 and 2 held the blobs in the arrays
(``thumb_*``, ``feat_*``); they still load, their blobs copied into a store.
:meth:`DatabaseState.save` / :meth:`DatabaseState.load` are the
``.npz`` form (a store beside it), also read from an older ``.keyframes.npz`` sidecar.

Strings are stored once each: the saved arrays hold a table of the distinct
strings (UTF-8 bytes + offsets) and per-keyframe int32 indices into it, so one
long value costs its own length once, not once per row.
"""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

import numpy as np

from airloop_core.atomic import atomic_write_bytes
from airloop_core.checkpoint import is_checkpoint, load_checkpoint
from airloop_core.geometry import as_pose
from airloop_core.verification import LocalFeatures
from airloop_ros.storage.database.names import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES
from airloop_ros.storage.keyframe_store import HEADER_BYTES, KeyframeStore, remove_unreferenced, store_name

if TYPE_CHECKING:
    from airloop_ros.storage.database.keyframe_database import KeyframeDatabase

_FORMAT = 3  # 1: fixed-width np.str_ columns; 2: blobs inside the arrays (both still read)
_READABLE = (1, 2, 3)


def rows_of(column: np.ndarray, sorter, ids: np.ndarray) -> np.ndarray:
    """Row of each of ``ids`` (all present) in an id column, through ``sorter`` (None: the column is sorted)."""
    pos = np.searchsorted(column, ids, sorter=sorter)
    return pos if sorter is None else sorter[pos]


class DatabaseState:
    """The saving and loading part of :class:`~airloop_ros.storage.database.KeyframeDatabase`."""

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
            rows = np.concatenate([rows_of(self._col("ids"), sorter, ids) for _, ids, _ in parts] or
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
        table = encode_strings(strings)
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
        table, envs, frames = loaded_strings(a, fmt, n, path)
        envs, frames = envs[order], frames[order]  # from here on, rows in id order
        sizes = np.array([len(s.encode("utf-8", "surrogatepass")) for s in table], np.int64)
        for what, idx, limit in (("environment name", envs, MAX_ENVIRONMENT_BYTES),
                                 ("frame_id", frames, MAX_FRAME_ID_BYTES)):
            over = np.flatnonzero(sizes[idx] > limit) if n else ()
            if len(over):
                raise ValueError(f"keyframe database {path}: keyframe {int(sorted_ids[over[0]])}: {what} is "
                                 f"{int(sizes[idx[over[0]]])} bytes (UTF-8); the limit is {limit}")
        poses = loaded_poses(np.asarray(a["poses"]), n, sorted_ids, order, path)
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
        db._new_rows(n)  # every column written (the blob offsets below only where there are blobs)
        c = db._cols
        c["ids"][:n] = sorted_ids
        c["stamps_ns"][:n] = np.asarray(a["stamps_ns"])[order]
        c["envs"][:n] = remap[envs] if n else 0
        c["frames"][:n] = remap[frames] if n else 0
        c["poses"][:n] = poses
        db._loaded_versions(np.asarray(a["model_versions"])[order])
        db._stamps_sorted = bool((np.diff(c["stamps_ns"][:n]) >= 0).all())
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
                    self._keep_thumbnail(row, int(self._cols["ids"][row]), jpeg)
        for kid, f in read_feature_arrays(a, a["ids"], path):
            self.set_features(kid, f)


def encode_strings(values: list[str]) -> dict[str, np.ndarray]:
    """Distinct strings (in this order) as the saved table: UTF-8 bytes + offsets."""
    blobs = [v.encode("utf-8", "surrogatepass") for v in values]
    offsets = np.zeros(len(blobs) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(b) for b in blobs], dtype=np.int64)
    return {"str_offsets": offsets, "str_data": np.frombuffer(b"".join(blobs), dtype=np.uint8)}


def read_string_table(a: dict, source: str) -> list[str]:
    off, data = a["str_offsets"], a["str_data"]
    if off.ndim != 1 or len(off) < 1 or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != len(data):
        raise ValueError(f"keyframe database {source}: string table offsets are inconsistent")
    raw = data.tobytes()
    try:
        return [raw[off[i]:off[i + 1]].decode("utf-8", "surrogatepass") for i in range(len(off) - 1)]
    except UnicodeDecodeError as exc:
        raise ValueError(f"keyframe database {source}: string table is not UTF-8 ({exc})") from None


def loaded_strings(a: dict, fmt: int, n: int, path: str) -> tuple[list[str], np.ndarray, np.ndarray]:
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
    table = read_string_table(a, path)
    cols = []
    for k in ("envs", "frame_ids"):
        idx = np.asarray(a[k])
        if idx.ndim != 1 or (n and (idx.dtype.kind not in "iu" or idx.min() < 0 or idx.max() >= len(table))):
            raise ValueError(f"keyframe database {path}: {k} indexes outside its string table")
        cols.append(idx.astype(np.int64))
    return table, cols[0], cols[1]


def loaded_poses(poses: np.ndarray, n: int, sorted_ids: np.ndarray, order: np.ndarray, path: str) -> np.ndarray:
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


def read_feature_arrays(a: dict, ids: np.ndarray, path: str):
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
