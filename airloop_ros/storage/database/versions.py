"""The model version of each keyframe's descriptor, and moving keyframes to a newer one.

Re-embedding moves a few keyframes at a time
(:meth:`DescriptorVersions.update_descriptors`, the stalest first:
:meth:`DescriptorVersions.stalest`), so the database holds descriptors of
several versions while it catches up; :attr:`DescriptorVersions.version` is
the oldest of them and :meth:`DescriptorVersions.lag` says how far behind a
model version the rows are. Each query result's record carries the version
of the matched descriptor.
"""

from __future__ import annotations

import numpy as np


class DescriptorVersions:
    """The version part of :class:`~airloop_ros.storage.database.KeyframeDatabase`: the ``versions`` and
    ``reached`` columns and the count of rows at each version."""

    def _init_versions(self) -> None:
        self._version_counts: dict[int, int] = {}  # model version -> rows at it
        self._reached = 0  # next value of the "reached" column
        self._empty_version = 0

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

    def _new_row_version(self, row: int, version: int) -> None:
        """A new row ``row`` holds a descriptor of ``version``, reached now."""
        c = self._cols
        c["versions"][row], c["reached"][row] = version, self._reached
        self._reached += 1
        self._version_counts[version] = self._version_counts.get(version, 0) + 1

    def _loaded_versions(self, versions: np.ndarray) -> None:
        """The rows of a loaded state hold descriptors of ``versions``, reached in row order."""
        n, c = self._n, self._cols
        c["versions"][:n] = versions
        c["reached"][:n] = np.arange(n)  # in id order, as they arrived
        self._reached = n
        self._version_counts = {int(v): int(k) for v, k in zip(*np.unique(c["versions"][:n], return_counts=True))}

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
