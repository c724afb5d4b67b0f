"""The similarity-aware memory's checkpoint: its items, metadata and relation matrix as numpy arrays.

:class:`MemoryState` is a mixin of :class:`.buffer.SimilarityMemory` (its state is set up there).
``state_dict`` saves the stored slots and the relations as computed; ``load_state_dict`` restores
them without relabelling, after refusing a state whose capacity, items, ``cross_env`` policy or
labeler would make the saved relations disagree with the ones future pushes compute. The mining
descriptors, when the memory has any, are saved too (``descriptors``, optional: a state without them
loads with none), so that a resumed learner mines what the uninterrupted one would.
"""

from __future__ import annotations

import json

import numpy as np

from .relations import NEGATIVE, POSITIVE, UNKNOWN

__all__ = ["MemoryState"]

_STATE_VERSION = 1


class MemoryState:
    """Mixin of :class:`.buffer.SimilarityMemory` (its state is set up there)."""

    def _labeler_config(self) -> str:
        cfg = self.labeler.config() if callable(getattr(self.labeler, "config", None)) else {}
        return json.dumps(cfg, sort_keys=True)

    def state_dict(self) -> dict[str, np.ndarray]:
        """All state as numpy arrays (``np.savez(path, **memory.state_dict())`` works).

        Only the stored slots ``0..n-1`` are saved; the relation matrix is saved
        as computed, so loading restores it without relabelling.
        """
        n = self._size
        sd = {
            "version": np.array(_STATE_VERSION),
            "capacity": np.array(self.capacity),
            "item_shape": np.array(self.item_shape, dtype=np.int64),
            "item_dtype": np.array(self.item_dtype.str),
            "labeler": np.array(self._labeler_config()),
            "cross_env": np.array(self.cross_env),
            "size": np.array(n),
            "head": np.array(self._head),
            "pushes": np.array(self._pushes),
            "items": self._items[:n].copy(),
            "relations": self._S[:n, :n].copy(),
            "id": self._id[:n].copy(),
            "stamp": self._stamp[:n].copy(),
            "env": np.array([self._env_names[c] for c in self._env[:n]], dtype=str),
            "pose": self._pose[:n].copy(),
            "index": self._index[:n].copy(),
            "has_index": self._has_index[:n].copy(),
        }
        if self._depth is not None:
            sd["depth"] = self._depth[:n].copy()
        if self._desc is not None:
            sd["descriptors"] = self._desc[:n].copy()
        return sd

    def load_state_dict(self, sd: dict, strict_labeler: bool = True) -> None:
        """Restore ``state_dict()`` output; ValueError/KeyError naming a mismatch.

        Refuses another capacity, item shape/dtype, cross_env policy or (when
        ``strict_labeler``) labeler configuration, because the saved relations
        would then disagree with the ones future pushes compute.
        """
        need = ["version", "capacity", "item_shape", "item_dtype", "labeler", "cross_env", "size", "head",
                "pushes", "items", "relations", "id", "stamp", "env", "pose", "index", "has_index"]
        for k in need:
            if k not in sd:
                raise KeyError(f"memory state_dict is missing {k!r}")
        if int(sd["version"]) != _STATE_VERSION:
            raise ValueError(f"memory state version {int(sd['version'])} != supported {_STATE_VERSION}")
        checks = {
            "capacity": (int(sd["capacity"]), self.capacity),
            "item_shape": (tuple(int(x) for x in np.asarray(sd["item_shape"])), self.item_shape),
            "item_dtype": (np.dtype(str(sd["item_dtype"])), self.item_dtype),
            "cross_env": (str(sd["cross_env"]), self.cross_env),
        }
        if strict_labeler:
            checks["labeler"] = (str(sd["labeler"]), self._labeler_config())
        for k, (got, want) in checks.items():
            if got != want:
                raise ValueError(f"memory state {k} mismatch: checkpoint has {got}, this memory has {want}")
        n = int(sd["size"])
        head = int(sd["head"])
        if not (0 <= n <= self.capacity) or not (0 <= head < self.capacity):
            raise ValueError(f"memory state size={n}/head={head} invalid for capacity {self.capacity}")
        if n < self.capacity and head != n % self.capacity:
            raise ValueError(f"memory state head={head} inconsistent with size={n}")
        shapes = {
            "items": (n,) + self.item_shape,
            "relations": (n, n),
            "id": (n,),
            "stamp": (n,),
            "env": (n,),
            "pose": (n, 7),
            "index": (n,),
            "has_index": (n,),
        }
        if sd.get("descriptors") is not None:
            d = np.asarray(sd["descriptors"])
            if d.ndim != 2 or d.shape[0] != n or not np.issubdtype(d.dtype, np.floating):
                raise ValueError(f"memory state 'descriptors' must be a float (size, D) array, got {d.dtype} {d.shape}")
        if self._depth is not None:
            if "depth" not in sd:
                raise KeyError("memory state_dict is missing 'depth' (the labeler needs depth)")
            shapes["depth"] = (n,) + self._depth.shape[1:]
        for k, shp in shapes.items():
            if tuple(np.shape(sd[k])) != shp:
                raise ValueError(f"memory state {k!r} has shape {np.shape(sd[k])}, expected {shp}")
        rel = np.asarray(sd["relations"])
        if not np.array_equal(rel, rel.T):
            raise ValueError("memory state 'relations' is not symmetric")
        if n and not np.all(np.diag(rel) == UNKNOWN):
            raise ValueError("memory state 'relations' has a labelled diagonal (must be UNKNOWN)")
        self.clear()
        self._items[:n] = sd["items"]
        self._S[:n, :n] = rel
        self._id[:n] = sd["id"]
        self._stamp[:n] = sd["stamp"]
        self._pose[:n] = sd["pose"]
        self._index[:n] = sd["index"]
        self._has_index[:n] = sd["has_index"]
        if self._depth is not None:
            self._depth[:n] = sd["depth"]
        if sd.get("descriptors") is not None:
            self._desc = np.full((self.capacity, np.shape(sd["descriptors"])[1]), np.nan, np.float32)
            self._desc[:n] = sd["descriptors"]
        for k, name in enumerate(np.asarray(sd["env"]).tolist()):
            code = self._env_codes.get(name)
            if code is None:
                code = len(self._env_names)
                self._env_names.append(name)
                self._env_codes[name] = code
            self._env[k] = code
        self._pos[:n] = (rel == POSITIVE).sum(axis=1)
        self._neg[:n] = (rel == NEGATIVE).sum(axis=1)
        self._size = n
        self._head = head
        self._pushes = int(sd["pushes"])
