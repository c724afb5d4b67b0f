"""A uniform hash grid over 2-D positions: which ids lie within a radius of a point.

Keyframes' map poses move after every optimisation and a query asks for the few keyframes
near one pose, so the structure must update one id in O(1) and answer a radius query by
looking at the cells the disc overlaps only, never at every id. A hash grid does both; a
k-d tree would need rebuilding as poses move. Cells are squares of ``cell_m``: a query of
radius r reads ``(2 ceil(r / cell_m) + 1)^2`` cells, so ``cell_m`` near the usual radius keeps
that at 9.

Not thread-safe: its owner holds the lock (:class:`airloop_ros.pipeline.proximity.ProximityMap`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["SpatialGrid"]


class SpatialGrid:
    """Ids at 2-D positions; :meth:`set` moves or adds, :meth:`within` answers radius queries."""

    def __init__(self, cell_m: float):
        if not (math.isfinite(cell_m) and cell_m > 0):
            raise ValueError(f"cell_m must be finite and > 0, got {cell_m}")
        self.cell_m = float(cell_m)
        self._cells: dict[tuple[int, int], set[int]] = {}
        self._where: dict[int, tuple[tuple[int, int], float, float]] = {}

    def __len__(self) -> int:
        return len(self._where)

    def __contains__(self, key: int) -> bool:
        return int(key) in self._where

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        return (math.floor(x / self.cell_m), math.floor(y / self.cell_m))

    def set(self, key: int, x: float, y: float) -> None:
        """Put ``key`` at (x, y), moving it if it was elsewhere. Non-finite positions raise ValueError."""
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"position of {key} is not finite: ({x}, {y})")
        key = int(key)
        cell = self._cell(x, y)
        old = self._where.get(key)
        if old is not None and old[0] != cell:
            self._discard(key, old[0])
        if old is None or old[0] != cell:
            self._cells.setdefault(cell, set()).add(key)
        self._where[key] = (cell, float(x), float(y))

    def remove(self, key: int) -> bool:
        old = self._where.pop(int(key), None)
        if old is None:
            return False
        self._discard(int(key), old[0])
        return True

    def _discard(self, key: int, cell: tuple[int, int]) -> None:
        members = self._cells.get(cell)
        if members is not None:
            members.discard(key)
            if not members:
                del self._cells[cell]

    def position(self, key: int) -> tuple[float, float] | None:
        w = self._where.get(int(key))
        return None if w is None else (w[1], w[2])

    def within(self, x: float, y: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """(ids, distances) of the ids within ``radius`` of (x, y), nearest first."""
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(radius)) or radius < 0:
            raise ValueError(f"bad query ({x}, {y}) radius {radius}")
        reach = math.ceil(radius / self.cell_m)
        cx, cy = self._cell(x, y)
        keys: list[int] = []
        for i in range(cx - reach, cx + reach + 1):
            for j in range(cy - reach, cy + reach + 1):
                members = self._cells.get((i, j))
                if members:
                    keys.extend(members)
        if not keys:
            return np.zeros(0, np.int64), np.zeros(0)
        pos = np.array([self._where[k][1:] for k in keys])
        d = np.hypot(pos[:, 0] - x, pos[:, 1] - y)
        keep = d <= radius
        ids, d = np.array(keys, np.int64)[keep], d[keep]
        order = np.lexsort((ids, d))  # nearest first, ties by id: a deterministic order
        return ids[order], d[order]
