"""Sessions of :class:`.graph.PoseGraph`: starting from an earlier session's graph, and writing this
one out (TUM trajectory, g2o graph, the session folder a later session loads; formats in :mod:`.io`).
"""

from __future__ import annotations

import gtsam
import numpy as np

from airloop_core.geometry import as_pose

from .covariance import check_covariance
from .io import write_g2o, write_session, write_tum
from .pose3 import to_pose3

__all__ = ["Sessions"]


class Sessions:
    """Mixin of :class:`.graph.PoseGraph` (its state is set up there)."""

    def load_session(self, ids, stamps, poses, edges, odometry=None) -> int:
        """Start from an earlier session's graph; returns the number of keyframes loaded.

        ``ids`` (n,) increasing, ``stamps`` (n,) increasing, ``poses`` (n, 7) its optimised
        keyframe poses (map frame), ``edges`` [(from id, to id, T_from_to pose7, ROS-order
        covariance)] as :func:`airloop_core.posegraph.io.read_g2o` gives them, ``odometry``
        (n, 7) its raw keyframe odometry (default: the optimised poses). An edge between
        consecutive keyframes is odometry, any other a loop (robust kernel). Where consecutive
        keyframes have no odometry edge a segment starts (the file keeps no priors): the first
        is anchored as the first keyframe always is, later ones weakly where they were, so the
        loaded loops decide again how they fit. The map frame stays the old session's: the
        next keyframe added starts a segment of its own (``session_start``; today's odometry
        frame is not yesterday's), and loops to the old keyframes tie it in as after any reset.
        Only on an empty graph; bad input raises ``ValueError`` naming what, leaving the graph empty.
        """
        if len(self._ids):
            raise ValueError(f"load_session needs an empty graph; this one has {len(self._ids)} keyframes")
        ids = np.asarray(ids).ravel()
        n = len(ids)
        if n == 0:
            return 0
        if not np.issubdtype(ids.dtype, np.integer) or np.any(ids < 0):
            raise ValueError("session keyframe ids must be non-negative integers")
        ids = ids.astype(np.int64)
        st = np.asarray(stamps, dtype=np.float64).ravel()
        if len(st) != n or not np.all(np.isfinite(st)):
            raise ValueError(f"session stamps must be {n} finite values, got {len(st)}")
        if np.any(np.diff(ids) <= 0) or np.any(np.diff(st) <= 0):
            raise ValueError("session keyframe ids and stamps must both increase")
        opt = [as_pose(p, f"session keyframe {int(k)} pose") for k, p in zip(ids, np.asarray(poses).reshape(n, 7))]
        odo = opt if odometry is None else [as_pose(p, f"session keyframe {int(k)} odometry pose")
                                             for k, p in zip(ids, np.asarray(odometry).reshape(n, 7))]
        index = {int(k): i for i, k in enumerate(ids)}
        factors: list[tuple] = []
        chained = set()
        for a, b, rel, cov in edges:
            if int(a) not in index or int(b) not in index:
                raise ValueError(f"session edge {a} -> {b} names a keyframe that is not in the session")
            i, j = index[int(a)], index[int(b)]
            if i == j:
                raise ValueError(f"session edge {a} -> {b} joins a keyframe to itself")
            rel = as_pose(rel, f"session edge {a} -> {b} pose")
            cov = check_covariance(cov, f"session edge {a} -> {b} covariance")
            odometric = j == i + 1 and j not in chained
            if odometric:
                chained.add(j)
            factors.append(("odom" if odometric else "loop", i, j, rel, cov))
        segment, segments = 0, []
        for i in range(n):
            if i > 0 and i not in chained:
                segment += 1
                factors.append(("prior", i, i, opt[i], self.reset_cov))
            segments.append(segment)
        factors.insert(0, ("prior", 0, 0, opt[0], self.prior_cov))
        values = gtsam.Values()
        for i in range(n):
            values.insert(i, to_pose3(opt[i]))
        self._ids, self._stamps = [int(k) for k in ids], [float(t) for t in st]
        self._odom, self._odom_cov, self._segment = list(odo), [None] * n, segments
        self._index = index
        for kind, i, j, _, _ in factors:
            if kind == "loop":
                self._loop_pairs.add((min(i, j), max(i, j)))
                self.n_loops += 1
        self._commit(factors, values, iterations=self.extra_iterations)
        self._session_start = True
        self.n_loaded = n
        return n

    def _file_edges(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """(from id, to id, pose7, ROS covariance) of the odometry and loop edges: g2o keeps no priors."""
        return [(a, b, p, c) for k, a, b, p, c in self.edges() if k != "prior"]

    def write_tum(self, path):
        """Optimised keyframe trajectory as TUM (atomic)."""
        _, stamps, poses = self.trajectory()
        return write_tum(path, stamps, poses)

    def write_session(self, folder):
        """The session folder a later session starts from (:func:`.io.write_session`, :meth:`load_session`):
        one TUM file per group of :meth:`groups`, the segments that share a frame."""
        ids, stamps, poses = self.trajectory()
        _, _, odom = self.odometry_trajectory()
        edges = self._file_edges()
        return write_session(folder, ids, stamps, poses, odom, edges, groups=self.groups())

    def write_g2o(self, path):
        """The graph (optimised poses, odometry and loop edges; priors are not part of g2o) as g2o (atomic)."""
        ids, _, poses = self.trajectory()
        edges = self._file_edges()
        return write_g2o(path, ids, poses, edges)
