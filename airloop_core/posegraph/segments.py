"""Segments of :class:`.graph.PoseGraph` and the groups that accepted loops tie them into.

A segment is one unbroken odometry chain (a reset, an odometry jump or a new session starts the
next); segments that no loop ties share no frame, so the consistency gate and the session files
ask which group each keyframe is in.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Segments"]


class Segments:
    """Mixin of :class:`.graph.PoseGraph` (its state is set up there)."""

    @property
    def n_segments(self) -> int:
        return (self._segment[-1] + 1) if self._segment else 0

    def _components(self) -> list[int]:
        """Per segment, the smallest segment it is tied to by accepted loops (union-find)."""
        root = list(range(self.n_segments))

        def find(a):
            while root[a] != a:
                root[a] = root[root[a]]
                a = root[a]
            return a
        for kind, i, j, _, _ in self._factors:
            if kind == "loop":
                a, b = find(self._segment[i]), find(self._segment[j])
                root[max(a, b)] = min(a, b)
        return [find(a) for a in range(len(root))]

    def groups(self) -> np.ndarray:
        """(n,) per keyframe (keyframe order) the group of segments accepted loops tie it into: the
        smallest segment index of the group. Keyframes of one group lie in one consistent frame."""
        comp = self._components()
        return np.array([comp[s] for s in self._segment], dtype=np.int64)
