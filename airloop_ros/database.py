"""The node's keyframe database: descriptors for retrieval plus what re-embedding needs.

Per keyframe it keeps id, stamp, environment, pose (or NaN), the camera frame
id, the model version its descriptor came from, and a compact JPEG thumbnail
at the model's input size so the descriptor can be recomputed when the model
improves (:meth:`KeyframeDatabase.replace_descriptors`).

Retrieval goes through :class:`airloop_core.index.DescriptorIndex`, one per
environment when ``within_environment`` (poses of different environments
live in different maps, so a cross-environment "loop" has no meaning), else a
single index for everything.

Not thread-safe: callers serialise every use (in the node, the lock of
:class:`airloop_ros.retrieval.RetrievalState`, which also guards the query model).

Strings are bounded (:data:`MAX_FRAME_ID_BYTES`, :data:`MAX_ENVIRONMENT_BYTES`,
UTF-8) and stored once each: the saved arrays hold a table of the distinct
strings (UTF-8 bytes + offsets) and per-keyframe int32 indices into it, so one
long value costs its own length once, not once per row.

Saved form: :meth:`KeyframeDatabase.state_arrays` is a flat dict of named numpy
arrays, the section of a node state file the database owns (see
:mod:`airloop_ros.trainer`); a later format adds per-keyframe arrays (row-aligned
with ``ids``) under new names. The verification features of the keyframes that
have them (:meth:`KeyframeDatabase.set_features`) are such arrays (``feat_*``:
per-keyframe counts, -1 for none, and the concatenated keypoints, descriptors,
depths and colours); a state without them loads, its keyframes without
features (verification then starts with new keyframes). :meth:`KeyframeDatabase.load` reads it from a
node state file, or from an older ``.keyframes.npz`` sidecar.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from airloop_core.atomic import atomic_write_bytes
from airloop_core.checkpoint import is_checkpoint, load_checkpoint
from airloop_core.geometry import as_pose
from airloop_core.index import DescriptorIndex, Match
from airloop_core.verification import LocalFeatures

from .conversions import decode_thumbnail, encode_thumbnail

__all__ = ["KeyframeRecord", "KeyframeDatabase", "MAX_ENVIRONMENT_BYTES", "MAX_FRAME_ID_BYTES", "text_too_long"]

_FORMAT = 2  # 1: fixed-width np.str_ columns (still read)
_READABLE = (1, 2)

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


@dataclass(frozen=True)
class KeyframeRecord:
    id: int
    stamp_ns: int  # the image header stamp exactly (outputs copy it)
    stamp: float
    env: str
    pose: np.ndarray | None
    frame_id: str
    version: int


class KeyframeDatabase:
    def __init__(self, dim: int, within_environment: bool = True, thumbnail_quality: int = 90,
                 keep_thumbnails: bool = True):
        if not 1 <= int(thumbnail_quality) <= 100:
            raise ValueError(f"thumbnail_quality must be in [1, 100], got {thumbnail_quality}")
        self.dim = int(dim)
        self.within_environment = bool(within_environment)
        self.thumbnail_quality = int(thumbnail_quality)
        self.keep_thumbnails = bool(keep_thumbnails)
        self._indexes: dict[str, DescriptorIndex] = {}
        # index key -> keyframe ids in that index's insertion order
        self._order: dict[str, list[int]] = {}
        self._records: dict[int, KeyframeRecord] = {}
        self._by_stamp: dict[int, int] = {}  # image stamp (ns) -> keyframe id (the newest at that stamp)
        self._thumbs: dict[int, bytes] = {}
        self._features: dict[int, LocalFeatures] = {}  # verification features, per keyframe that has them
        self.version = 0  # model version of the descriptors (after a full re-embed: all of them)

    # ------------------------------------------------------------------ basics
    def _key(self, env: str) -> str:
        return env if self.within_environment else ""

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
        return sum(len(b) for b in self._thumbs.values())

    def set_features(self, kid: int, features: LocalFeatures) -> None:
        """Keep a stored keyframe's verification features (KeyError for an unknown keyframe)."""
        if int(kid) not in self._records:
            raise KeyError(f"keyframe {kid} is not in the database")
        if not isinstance(features, LocalFeatures):
            raise TypeError(f"features must be LocalFeatures, got {type(features).__name__}")
        self._features[int(kid)] = features

    def features(self, kid: int) -> LocalFeatures | None:
        """The keyframe's verification features, None when it has none."""
        return self._features.get(int(kid))

    def feature_bytes(self) -> int:
        return sum(f.nbytes for f in self._features.values())

    def versions(self) -> np.ndarray:
        return np.array([r.version for r in self._records.values()], dtype=np.int64)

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
        stamp = int(stamp_ns) * 1e-9
        _check_text("environment name", env, MAX_ENVIRONMENT_BYTES)
        _check_text("frame_id", frame_id, MAX_FRAME_ID_BYTES)
        if kid in self._records:
            raise ValueError(f"keyframe {kid} is already in the database")
        key = self._key(env)
        index = self._indexes.get(key)
        if index is None:
            index = self._indexes[key] = DescriptorIndex(self.dim, exact=True)
            self._order[key] = []
        index.add([kid], np.asarray(descriptor, dtype=np.float32)[None], [float(stamp)])
        self._order[key].append(kid)
        p = None if pose is None else as_pose(pose, f"keyframe {kid} pose")
        self._records[kid] = KeyframeRecord(kid, int(stamp_ns), stamp, str(env), p, str(frame_id), int(version))
        self._by_stamp[int(stamp_ns)] = kid
        if self.keep_thumbnails:
            if thumbnail_jpeg is not None:
                self._thumbs[kid] = bytes(thumbnail_jpeg)
            elif thumbnail_rgb is not None:
                self._thumbs[kid] = encode_thumbnail(thumbnail_rgb, self.thumbnail_quality)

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
        """Index key -> ids in insertion order (a copy: a plan for re-embedding)."""
        return {k: list(v) for k, v in self._order.items()}

    def thumbnails(self, ids) -> np.ndarray:
        """Decoded thumbnails (n, h, w, 3) of ``ids``; KeyError when one was not kept."""
        missing = [i for i in ids if int(i) not in self._thumbs]
        if missing:
            raise KeyError(f"no thumbnail stored for keyframes {missing[:5]} (keep_thumbnails off?)")
        return np.stack([decode_thumbnail(self._thumbs[int(i)]) for i in ids])

    def can_reembed(self) -> bool:
        return all(kid in self._thumbs for kid in self._records)

    def replace_descriptors(self, new: dict[str, np.ndarray], version: int) -> None:
        """Swap every index's vectors at once (``new[key]`` ordered as ``layout()[key]``).

        The caller embeds outside its lock and catches up keyframes added
        meanwhile before calling; a layout mismatch is refused so a stale plan can
        never pair descriptors with the wrong ids.
        """
        if set(new) != set(self._order):
            raise ValueError(f"re-embed covers indexes {sorted(new)}, database has {sorted(self._order)}")
        for key, descs in new.items():
            if len(descs) != len(self._order[key]):
                raise ValueError(f"re-embed of index {key!r} has {len(descs)} rows, index has {len(self._order[key])}")
        for key, descs in new.items():
            self._indexes[key].replace_descriptors(descs)
        for kid, r in self._records.items():
            self._records[kid] = KeyframeRecord(r.id, r.stamp_ns, r.stamp, r.env, r.pose, r.frame_id, int(version))
        self.version = int(version)

    # ------------------------------------------------------------------ persistence
    def state_arrays(self, extra: dict | None = None) -> dict[str, np.ndarray]:
        """Everything as numpy arrays (np.savez-able, no pickles).

        ``extra``: more named scalars/arrays to store with it (the engine's
        keyframe counter and environment); they come back from :meth:`load`'s
        ``extra`` output. Taking the arrays is quick (copies); writing them is
        :meth:`write_arrays`, which needs no lock on the database.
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
                descs.append(d[row])
        thumbs = [self._thumbs.get(k, b"") for k in ids]
        lengths = np.array([len(t) for t in thumbs], dtype=np.int64)
        table, where = _string_table(envs + keys + frames)
        out = {f"extra_{k}": np.asarray(v) for k, v in (extra or {}).items()}
        return out | table | self._feature_arrays(ids) | {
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
            "descriptors": np.array(descs, dtype=np.float32).reshape(-1, self.dim),
            "thumb_lengths": lengths,
            "thumb_data": np.frombuffer(b"".join(thumbs), dtype=np.uint8),
        }

    def _feature_arrays(self, ids: list[int]) -> dict[str, np.ndarray]:
        """Verification features row-aligned with ``ids`` (one kind: the most common; others are not saved)."""
        feats = [self._features.get(k) for k in ids]
        kinds = [f.kind for f in feats if f is not None]
        if not kinds:
            return {}
        kind = max(set(kinds), key=kinds.count)
        kept = [f if f is not None and f.kind == kind else None for f in feats]
        have = [f for f in kept if f is not None]
        width = have[0].descriptors.shape[1]

        def cat(name, shape, dtype, fill):
            parts = [getattr(f, name) if getattr(f, name) is not None else np.full((len(f),) + shape, fill, dtype)
                     for f in have]
            return np.concatenate(parts).astype(dtype).reshape((-1,) + shape)

        return {
            "feat_kind": np.array(kind),
            "feat_counts": np.array([-1 if f is None else len(f) for f in kept], dtype=np.int64),
            "feat_image_size": np.array([(0, 0) if f is None else f.image_size for f in kept], np.int64).reshape(-1, 2),
            "feat_has_depth": np.array([f is not None and f.depth is not None for f in kept]),
            "feat_has_colour": np.array([f is not None and f.colours is not None for f in kept]),
            "feat_white": np.array([np.zeros(3) if f is None or f.white is None else f.white for f in kept],
                                   np.float32).reshape(-1, 3),
            "feat_keypoints": cat("keypoints", (2,), np.float32, 0),
            "feat_descriptors": cat("descriptors", (width,), have[0].descriptors.dtype, 0),
            "feat_depth": cat("depth", (), np.float32, np.nan),
            "feat_colours": cat("colours", (3,), np.uint8, 0),
        }

    def _load_features(self, a: dict, ids: np.ndarray, path: str) -> None:
        if "feat_counts" not in a:
            return  # a state from before verification: no features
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
            self._features[int(ids[i])] = f

    @staticmethod
    def write_arrays(path, arrays: dict[str, np.ndarray]) -> None:
        """Atomically write :meth:`state_arrays` output as an .npz file."""
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())

    def save(self, path, extra: dict | None = None) -> None:
        self.write_arrays(path, self.state_arrays(extra))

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
            return cls.from_arrays(arrays, str(path), within_environment, thumbnail_quality, keep_thumbnails)
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise
        except Exception as exc:  # zip/npy errors come in many types
            raise ValueError(f"keyframe database {path} is unreadable: {exc}") from None
        return cls.from_arrays(a, str(path), within_environment, thumbnail_quality, keep_thumbnails)

    @classmethod
    def from_arrays(cls, a: dict, source: str = "arrays", within_environment: bool = True,
                    thumbnail_quality: int = 90, keep_thumbnails: bool = True) -> tuple["KeyframeDatabase", dict]:
        """(database, extra) from :meth:`state_arrays` output (this format or format 1)."""
        path = source
        need = {"format", "dim", "version", "ids", "stamps_ns", "envs", "frame_ids", "poses",
                "model_versions", "descriptors", "thumb_lengths", "thumb_data"}
        if not need <= set(a):
            raise ValueError(f"keyframe database {path} lacks {sorted(need - set(a))}")
        fmt = int(a["format"])
        if fmt not in _READABLE:
            raise ValueError(f"keyframe database {path} has format {fmt}, expected one of {list(_READABLE)}")
        n = len(a["ids"])
        for k in ("stamps_ns", "envs", "frame_ids", "poses", "model_versions", "descriptors", "thumb_lengths"):
            if len(a[k]) != n:
                raise ValueError(f"keyframe database {path}: {k} has {len(a[k])} rows, ids has {n}")
        if int(a["thumb_lengths"].sum()) != len(a["thumb_data"]):
            raise ValueError(f"keyframe database {path}: thumbnail data is truncated")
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
        db = cls(int(a["dim"]), within_environment, thumbnail_quality, keep_thumbnails)
        offsets = np.concatenate([[0], np.cumsum(a["thumb_lengths"])])
        data = a["thumb_data"].tobytes()
        # Ids grow with time, so id order is insertion order whatever the index layout was.
        for i in np.argsort(a["ids"], kind="stable"):
            pose = a["poses"][i]
            kid = int(a["ids"][i])
            try:
                db.add(kid, int(a["stamps_ns"][i]), envs[i], None if np.isnan(pose).any() else pose,
                       frames[i], a["descriptors"][i], int(a["model_versions"][i]), None)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"keyframe database {path}: keyframe {kid}: {exc}") from None
            if keep_thumbnails and a["thumb_lengths"][i] > 0:
                db._thumbs[kid] = data[offsets[i]:offsets[i + 1]]
        db._load_features(a, a["ids"], path)
        db.version = int(a["version"])
        extra = {k[len("extra_"):]: (v.item() if v.ndim == 0 else v) for k, v in a.items() if k.startswith("extra_")}
        return db, extra
