"""Similarity-aware FIFO memory (paper Sec. IV-B): items + pairwise relations S.

The memory holds up to M items in a preallocated ring buffer of slots. Each
push overwrites the oldest slot and recomputes that slot's row and column of
the M x M int8 relation matrix S against every stored slot with ONE vectorised
labeler call, so ``S[i, j] = l(M[i], M[j])`` (paper eq. 6) holds at all times,
S is symmetric and ``S[i, i] = UNKNOWN`` (a frame is never its own positive).

Slots fill in order 0, 1, ..., M-1, so the stored slots are always
``0 .. len(memory) - 1``; ``relations`` is indexed BY SLOT, ``fifo_slots()``
gives the slots from oldest to newest. Not thread-safe: callers that push and
sample from different threads must hold a lock.

Environments: frames from different ``env`` names are related according to
``cross_env``: ``'unknown'`` (default; never trains on a cross-environment
guess), ``'negative'`` (environments are distinct places, e.g. TartanAir
scenes), or ``'label'`` (ask the labeler, e.g. frame-aligned Nordland seasons).
The learner normally ``clear()``s the memory per environment (reference code).

Checkpoints of the memory (``state_dict`` / ``load_state_dict``) are :mod:`.memory_state`.

Descriptors: a learner that mines negatives (:mod:`.mining`) keeps each slot's last descriptor here
(``set_descriptors``), so a push, ``clear`` or a load forgets it with the item it belongs to. They
are derived data, recomputed when missing, and not part of a checkpoint.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..geometry import as_pose
from .frame_meta import FrameMeta, StoredMeta
from .labelers.base import Labeler
from .memory_state import MemoryState
from .relations import NEGATIVE, POSITIVE, UNKNOWN

__all__ = ["SimilarityMemory", "CROSS_ENV_POLICIES"]

CROSS_ENV_POLICIES = ("unknown", "negative", "label")


class SimilarityMemory(MemoryState):
    """FIFO memory of ``capacity`` items with their relation matrix.

    ``item_shape``/``item_dtype``: every pushed item must match exactly (e.g.
    (120, 160, 3) uint8 frames or (C, h, w) float16 trunk features).
    ``labeler``: a ``Labeler`` (PoseLabeler, FrameOffsetLabeler,
    CovisibilityLabeler); its ``needs_depth`` decides whether depth is stored.
    """

    def __init__(
        self,
        capacity: int = 1000,
        item_shape: tuple[int, ...] | None = None,
        item_dtype=np.uint8,
        labeler: Labeler | None = None,
        cross_env: str = "unknown",
    ):
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"capacity must be a positive integer, got {capacity}")
        if item_shape is None:
            raise TypeError("SimilarityMemory needs item_shape, e.g. (120, 160, 3)")
        if labeler is None or not callable(getattr(labeler, "label", None)):
            raise TypeError(f"SimilarityMemory needs a labeler with a label() method, got {labeler!r}")
        if cross_env not in CROSS_ENV_POLICIES:
            raise ValueError(f"cross_env must be one of {CROSS_ENV_POLICIES}, got {cross_env!r}")
        shape = tuple(int(s) for s in item_shape)
        if any(s < 1 for s in shape):
            raise ValueError(f"item_shape entries must be >= 1, got {item_shape}")
        self.capacity = int(capacity)
        self.item_shape = shape
        self.item_dtype = np.dtype(item_dtype)
        self.labeler = labeler
        self.cross_env = cross_env
        m = self.capacity
        self._items = np.zeros((m,) + shape, dtype=self.item_dtype)
        self._id = np.zeros(m, dtype=np.uint64)
        self._stamp = np.zeros(m, dtype=np.float64)
        self._env = np.full(m, -1, dtype=np.int32)
        self._pose = np.full((m, 7), np.nan)
        self._index = np.zeros(m, dtype=np.int64)
        self._has_index = np.zeros(m, dtype=bool)
        self._depth = None
        if getattr(labeler, "needs_depth", False):
            h, w = labeler.depth_shape
            self._depth = np.full((m, h, w), np.nan, dtype=np.float32)
        self._S = np.full((m, m), UNKNOWN, dtype=np.int8)
        self._desc: np.ndarray | None = None   # (m, D) float32, NaN rows unknown; allocated at first use
        self._pos = np.zeros(m, dtype=np.int32)
        self._neg = np.zeros(m, dtype=np.int32)
        self._env_names: list[str] = []
        self._env_codes: dict[str, int] = {}
        self._size = 0
        self._head = 0  # next slot to write == oldest slot once full
        self._pushes = 0

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return self._size

    @property
    def pushes(self) -> int:
        """Total frames pushed since construction/clear (monotonic)."""
        return self._pushes

    @property
    def relations(self) -> np.ndarray:
        """Read-only (n, n) int8 view of S indexed BY SLOT (n = len(self))."""
        return self._ro(self._S[: self._size, : self._size])

    @property
    def positive_counts(self) -> np.ndarray:
        """Read-only (n,) number of POSITIVE relations per slot."""
        return self._ro(self._pos[: self._size])

    @property
    def negative_counts(self) -> np.ndarray:
        """Read-only (n,) number of NEGATIVE relations per slot."""
        return self._ro(self._neg[: self._size])

    @property
    def ids(self) -> np.ndarray:
        """Read-only (n,) uint64 frame ids by slot."""
        return self._ro(self._id[: self._size])

    @staticmethod
    def _ro(a: np.ndarray) -> np.ndarray:
        v = a.view()
        v.flags.writeable = False
        return v

    def fifo_slots(self) -> np.ndarray:
        """Stored slots from oldest to newest (int64)."""
        if self._size < self.capacity:
            return np.arange(self._size, dtype=np.int64)
        return (self._head + np.arange(self.capacity, dtype=np.int64)) % self.capacity

    def _check_slots(self, slots) -> np.ndarray:
        s = np.asarray(slots)
        if s.dtype == bool or not np.issubdtype(s.dtype, np.integer):
            raise ValueError(f"slots must be integers, got dtype {s.dtype}")
        if s.size and (s.min() < 0 or s.max() >= self._size):
            raise ValueError(f"slots must be in [0, {self._size}), got min {s.min()} max {s.max()}")
        return s

    def items(self, slots) -> np.ndarray:
        """Copy of the items at ``slots`` (any integer array shape)."""
        return self._items[self._check_slots(slots)]

    def descriptors(self, slots) -> np.ndarray | None:
        """Copy of the last descriptors set for ``slots`` (shape ``slots.shape + (D,)``; NaN rows for a
        slot without one), or None when none was ever set since the memory was built, cleared or loaded."""
        s = self._check_slots(slots)
        return None if self._desc is None else self._desc[s]

    def set_descriptors(self, slots, ids, descriptors) -> int:
        """Keep ``descriptors`` (k, D) as the current ones of ``slots`` (k,), each only while the slot
        still holds the frame of ``ids`` (k,): a slot overwritten or a memory cleared since the caller
        read it is skipped. Returns how many were kept. ValueError for mismatched shapes, a
        dimension other than the one kept so far, or non-finite values."""
        slots = np.asarray(slots, np.int64).reshape(-1)
        ids = np.asarray(ids, np.uint64).reshape(-1)
        d = np.asarray(descriptors, np.float32)
        if d.ndim != 2 or d.shape[0] != slots.size or ids.size != slots.size:
            raise ValueError(f"set_descriptors needs (k,) slots and ids with (k, D) descriptors, got "
                             f"{slots.shape}, {ids.shape}, {d.shape}")
        if not np.isfinite(d).all():
            raise ValueError("set_descriptors: descriptors must be finite")
        if self._desc is not None and d.shape[1] != self._desc.shape[1]:
            raise ValueError(f"set_descriptors: dimension {d.shape[1]}, the memory keeps {self._desc.shape[1]}")
        keep = (slots >= 0) & (slots < self._size)
        keep[keep] &= self._id[slots[keep]] == ids[keep]
        if not keep.any():
            return 0
        if self._desc is None:
            self._desc = np.full((self.capacity, d.shape[1]), np.nan, np.float32)
        self._desc[slots[keep]] = d[keep]
        return int(keep.sum())

    def meta(self, slot: int) -> FrameMeta:
        """FrameMeta stored at ``slot`` (depth: the labeler-reduced map)."""
        s = int(self._check_slots(np.int64(slot)))
        pose = None if np.isnan(self._pose[s, 0]) else self._pose[s].copy()
        depth = None
        if self._depth is not None and not np.isnan(self._depth[s]).all():
            depth = self._depth[s].copy()
        return FrameMeta(
            id=int(self._id[s]),
            stamp=float(self._stamp[s]),
            env=self._env_names[self._env[s]],
            pose=pose,
            index=int(self._index[s]) if self._has_index[s] else None,
            depth=depth,
        )

    def clear(self) -> None:
        """Forget every item and relation (e.g. at an environment boundary)."""
        self._S.fill(UNKNOWN)
        self._pos.fill(0)
        self._neg.fill(0)
        self._env.fill(-1)
        self._pose.fill(np.nan)
        self._has_index.fill(False)
        if self._depth is not None:
            self._depth.fill(np.nan)
        self._desc = None
        self._env_names = []
        self._env_codes = {}
        self._size = 0
        self._head = 0
        self._pushes = 0

    # -------------------------------------------------------------------- push
    def _validate(self, item, meta: FrameMeta):
        if not isinstance(meta, FrameMeta):
            raise TypeError(f"meta must be a FrameMeta, got {type(meta).__name__}")
        a = np.asarray(item)
        if a.shape != self.item_shape:
            raise ValueError(f"item shape must be {self.item_shape}, got {a.shape}")
        if a.dtype != self.item_dtype:
            raise ValueError(f"item dtype must be {self.item_dtype}, got {a.dtype}")
        if not isinstance(meta.id, (int, np.integer)) or not (0 <= int(meta.id) < 2**64):
            raise ValueError(f"meta.id must be an integer in [0, 2**64), got {meta.id!r}")
        if not np.isfinite(float(meta.stamp)):
            raise ValueError(f"meta.stamp must be finite, got {meta.stamp}")
        if not isinstance(meta.env, str):
            raise ValueError(f"meta.env must be a str, got {type(meta.env).__name__}")
        pose = None if meta.pose is None else as_pose(meta.pose, "meta.pose")
        if meta.index is not None and not isinstance(meta.index, (int, np.integer)):
            raise ValueError(f"meta.index must be an int or None, got {meta.index!r}")
        return a, pose

    def push(self, item, meta: FrameMeta) -> int:
        """Store ``item`` in the oldest slot, relabel its row/column; returns the slot.

        Raises ValueError (item shape/dtype, NaN/inf pose or stamp, bad id/index,
        bad depth shape) or TypeError (meta not a FrameMeta) before touching state.
        """
        a, pose = self._validate(item, meta)
        depth = None
        if self._depth is not None and meta.depth is not None:
            depth = self.labeler.prepare_depth(meta.depth)
        slot = self._head
        n_after = min(self._size + 1, self.capacity)
        # Every stored slot except the one being overwritten.
        others = np.concatenate([np.arange(slot, dtype=np.int64), np.arange(slot + 1, n_after, dtype=np.int64)])
        code = self._env_codes.get(meta.env, -2)  # -2: env not seen yet, matches no slot
        if self.cross_env == "label":
            cand, cross = others, others[:0]
        else:
            same = self._env[others] == code
            cand, cross = others[same], others[~same]
        # Label first: a failing labeler leaves the memory untouched.
        labels = self._label(replace(meta, pose=pose, depth=depth), cand) if cand.size else None

        self._drop_relations(slot)
        if code == -2:
            code = len(self._env_names)
            self._env_names.append(meta.env)
            self._env_codes[meta.env] = code
        self._items[slot] = a
        self._id[slot] = np.uint64(int(meta.id))
        self._stamp[slot] = float(meta.stamp)
        self._env[slot] = code
        self._pose[slot] = np.nan if pose is None else pose
        self._has_index[slot] = meta.index is not None
        self._index[slot] = 0 if meta.index is None else int(meta.index)
        if self._depth is not None:
            self._depth[slot] = np.nan if depth is None else depth
        if self._desc is not None:
            self._desc[slot] = np.nan
        self._head = (slot + 1) % self.capacity
        self._size = n_after
        self._pushes += 1

        if labels is not None:
            self._S[slot, cand] = labels
            self._S[cand, slot] = labels
            pos = labels == POSITIVE
            neg = labels == NEGATIVE
            self._pos[cand] += pos
            self._neg[cand] += neg
            self._pos[slot] = int(pos.sum())
            self._neg[slot] = int(neg.sum())
        if self.cross_env == "negative" and cross.size:
            self._S[slot, cross] = NEGATIVE
            self._S[cross, slot] = NEGATIVE
            self._neg[cross] += 1
            self._neg[slot] += cross.size
        return slot

    def _label(self, new: FrameMeta, cand: np.ndarray) -> np.ndarray:
        stored = StoredMeta(
            id=self._id[cand],
            stamp=self._stamp[cand],
            pose=self._pose[cand],
            index=self._index[cand],
            has_index=self._has_index[cand],
            depth=None if self._depth is None else self._depth[cand],
        )
        labels = np.asarray(self.labeler.label(new, stored))
        if labels.shape != cand.shape:
            raise ValueError(f"labeler returned shape {labels.shape}, expected {cand.shape}")
        if labels.dtype != np.int8:
            raise ValueError(f"labeler must return int8 relations, got dtype {labels.dtype}")
        return labels

    def _drop_relations(self, slot: int) -> None:
        """Remove the relations of the frame leaving ``slot`` (row, column, counts)."""
        if slot >= self._size:
            return
        row = self._S[slot, : self._size]
        self._pos[: self._size] -= row == POSITIVE
        self._neg[: self._size] -= row == NEGATIVE
        self._pos[slot] = 0
        self._neg[slot] = 0
        self._S[slot, :] = UNKNOWN
        self._S[:, slot] = UNKNOWN

    # ------------------------------------------------------- outside evidence
    def slot_of(self, frame_id: int) -> int | None:
        """Slot holding the frame of id ``frame_id`` (None when it is not stored)."""
        hit = np.flatnonzero(self._id[: self._size] == np.uint64(int(frame_id)))
        return int(hit[0]) if hit.size else None

    def _set_relations(self, slot: int, others: np.ndarray, labels: np.ndarray) -> None:
        """Overwrite S[slot, others] (and the column) keeping the counts right."""
        old = self._S[slot, others]
        pos_delta = (labels == POSITIVE).astype(np.int32) - (old == POSITIVE)
        neg_delta = (labels == NEGATIVE).astype(np.int32) - (old == NEGATIVE)
        self._pos[others] += pos_delta
        self._neg[others] += neg_delta
        self._pos[slot] += int(pos_delta.sum())
        self._neg[slot] += int(neg_delta.sum())
        self._S[slot, others] = labels
        self._S[others, slot] = labels

    def mark_positive(self, id_a: int, id_b: int) -> bool:
        """Relate two stored frames as a positive pair whatever their poses say.

        For evidence the labeler cannot see (a geometrically verified revisit:
        odometry drifts, geometry does not). False, and nothing changes, when
        either id is not stored or both are the same frame. A later
        :meth:`update_poses` of either frame relabels the pair from poses.
        """
        a, b = self.slot_of(id_a), self.slot_of(id_b)
        if a is None or b is None or a == b:
            return False
        self._set_relations(a, np.array([b], np.int64), np.array([POSITIVE], np.int8))
        return True

    def share_negatives(self, source_id: int, target_id: int) -> int:
        """Give ``target_id`` the NEGATIVE relations of ``source_id`` where its own are UNKNOWN.

        For a frame of another session verified to be the same place as ``source_id`` (its poses
        live in another odometry frame, so the labeler cannot relate it to today's frames): what is
        clearly elsewhere from one view of a place is elsewhere from the other. That makes the older
        frame an anchor of its own, pulled towards today's view of the place and pushed from today's
        other places. Returns how many relations were set (0 when either id is not stored).
        """
        a, b = self.slot_of(source_id), self.slot_of(target_id)
        if a is None or b is None or a == b:
            return 0
        others = np.flatnonzero((self._S[a, : self._size] == NEGATIVE) & (self._S[b, : self._size] == UNKNOWN))
        others = others[others != b]
        if others.size:
            self._set_relations(b, others, np.full(others.size, NEGATIVE, np.int8))
        return int(others.size)

    def update_poses(self, ids, poses) -> int:
        """Replace the poses of stored frames (e.g. a pose graph's optimised ones) and relabel them.

        ``ids`` (n,), ``poses`` (n, 7). Each stored frame's row and column of S
        are recomputed with the labeler against every other stored frame (the
        ``cross_env`` policy as at push), so S stays what pushing the frames with
        these poses would give. Ids not stored are skipped; returns how many
        frames were updated. ValueError (nothing changed) for a bad pose or a
        length mismatch.
        """
        ids = np.asarray(ids).reshape(-1)
        poses = np.asarray(poses, np.float64)
        if poses.shape != (len(ids), 7):
            raise ValueError(f"update_poses needs poses of shape ({len(ids)}, 7), got {poses.shape}")
        checked = [as_pose(p, f"poses[{k}]") for k, p in enumerate(poses)]
        slots = [(self.slot_of(int(i)), p) for i, p in zip(ids, checked)]
        slots = [(s, p) for s, p in slots if s is not None]
        for s, p in slots:
            self._pose[s] = p
        n = self._size
        for s, _ in slots:
            others = np.concatenate([np.arange(s, dtype=np.int64), np.arange(s + 1, n, dtype=np.int64)])
            if self.cross_env != "label":
                others = others[self._env[others] == self._env[s]]
            if others.size:
                self._set_relations(s, others, self._label(self.meta(s), others))
        return len(slots)
