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
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from airloop_core.atomic import atomic_write_bytes
from airloop_core.geometry import as_pose
from airloop_core.index import DescriptorIndex, Match

from .conversions import decode_thumbnail, encode_thumbnail

__all__ = ["KeyframeRecord", "KeyframeDatabase"]

_FORMAT = 1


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
        self._thumbs: dict[int, bytes] = {}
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

    def ids(self) -> list[int]:
        """Every keyframe id, ascending (= insertion order)."""
        return sorted(self._records)

    def thumbnail_bytes(self) -> int:
        return sum(len(b) for b in self._thumbs.values())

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
        out = {f"extra_{k}": np.asarray(v) for k, v in (extra or {}).items()}
        return out | {
            "format": np.array(_FORMAT),
            "dim": np.array(self.dim),
            "version": np.array(self.version),
            "ids": np.array(ids, dtype=np.uint64),
            "stamps_ns": np.array(stamps, dtype=np.int64),
            "envs": np.array(envs, dtype=np.str_),
            "keys": np.array(keys, dtype=np.str_),
            "frame_ids": np.array(frames, dtype=np.str_),
            "poses": np.array(poses, dtype=np.float64).reshape(-1, 7),
            "model_versions": np.array(versions, dtype=np.int64),
            "descriptors": np.array(descs, dtype=np.float32).reshape(-1, self.dim),
            "thumb_lengths": lengths,
            "thumb_data": np.frombuffer(b"".join(thumbs), dtype=np.uint8),
        }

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
        """(database, extra) saved by :meth:`save`; ValueError naming the problem on a bad file."""
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise
        except Exception as exc:  # zip/npy errors come in many types
            raise ValueError(f"keyframe database {path} is unreadable: {exc}") from None
        need = {"format", "dim", "version", "ids", "stamps_ns", "envs", "frame_ids", "poses",
                "model_versions", "descriptors", "thumb_lengths", "thumb_data"}
        if not need <= set(a):
            raise ValueError(f"keyframe database {path} lacks {sorted(need - set(a))}")
        if int(a["format"]) != _FORMAT:
            raise ValueError(f"keyframe database {path} has format {int(a['format'])}, expected {_FORMAT}")
        n = len(a["ids"])
        for k in ("stamps_ns", "envs", "frame_ids", "poses", "model_versions", "descriptors", "thumb_lengths"):
            if len(a[k]) != n:
                raise ValueError(f"keyframe database {path}: {k} has {len(a[k])} rows, ids has {n}")
        if int(a["thumb_lengths"].sum()) != len(a["thumb_data"]):
            raise ValueError(f"keyframe database {path}: thumbnail data is truncated")
        db = cls(int(a["dim"]), within_environment, thumbnail_quality, keep_thumbnails)
        offsets = np.concatenate([[0], np.cumsum(a["thumb_lengths"])])
        data = a["thumb_data"].tobytes()
        # Ids grow with time, so id order is insertion order whatever the index layout was.
        for i in np.argsort(a["ids"], kind="stable"):
            pose = a["poses"][i]
            kid = int(a["ids"][i])
            db.add(kid, int(a["stamps_ns"][i]), str(a["envs"][i]), None if np.isnan(pose).any() else pose,
                   str(a["frame_ids"][i]), a["descriptors"][i], int(a["model_versions"][i]), None)
            if keep_thumbnails and a["thumb_lengths"][i] > 0:
                db._thumbs[kid] = data[offsets[i]:offsets[i + 1]]
        db.version = int(a["version"])
        extra = {k[len("extra_"):]: (v.item() if v.ndim == 0 else v) for k, v in a.items() if k.startswith("extra_")}
        return db, extra
