"""Proximity proposals: the backend's map poses of older sessions' keyframes, searched near today's pose.

One concurrent part with its own lock: :meth:`ProximityMap.update` runs on the node's callback
thread (each ``airloop_msgs/KeyframePoses`` from the backend, through
:meth:`airloop_ros.pipeline.engine.Engine.update_map_poses`), :meth:`ProximityMap.propose` on the worker
thread for every keyframe. The maths is :mod:`airloop_core.proximity`.

*Older sessions* are the keyframes loaded with the node's state (ids below
``session_first_id``, the first id this run numbers). Only they are proposed: within today's
segment the odometry and the appearance retrieval already find the loops.

*Tied in*: the newest of today's keyframes that the backend has placed is in a group (segments
joined by accepted loops, ``KeyframePoses.groups``) that holds older keyframes. Then
``T_map_odom = T_map_newest * T_odom_newest^-1`` carries each new keyframe's odometry pose into
the older map, and the older keyframes of that group within the search disc are proposed.
A later message in which the group no longer holds them (the backend split the segment off
again) un-ties the session: counted ``tie_retractions``, proposals stop until it is tied again.

*A hypothesis before the tie-in*: the backend ties a session in only when two loops to the older
map agree (one loop could be wrong); across conditions appearance retrieval may find one true
loop and then none for a long way. So each verified loop from today's keyframe to a placed older
keyframe, while not tied in, is taken as a hypothesis of where today's odometry lies in the map
(``T_map_odom = T_map_match * T_match_query * T_odom_query^-1``; a monocular loop's unit
translation is left out: the two views overlap, so the query is near the match). For the next
``hypothesis_keyframes`` keyframes the older keyframes of that match's group near the predicted
pose are proposed as well (the same disc, without the graph's covariance), so that the second,
consistent loop the backend waits for is looked for where it must be. A wrong hypothesis costs
verification jobs (bounded per keyframe, and by ``MAX_HYPOTHESES``), never a loop: its proposals
look at places that do not match. Counted: ``hypotheses``, ``hypothesis_proposals``.

Bad input is counted per reason (``dropped.<reason>`` through ``drop``) and never raises into
the callback: :data:`REASONS`.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from airloop_core.geometry import QUAT_TOLERANCE, as_pose, as_rigid, pose_to_matrix, yaw_from_quat
from airloop_core.proximity import BadUncertainty, ProximityConfig, horizontal_sigma, search_radius, select_nearby
from airloop_core.spatial_grid import SpatialGrid

__all__ = ["MAX_HYPOTHESES", "ProximityMap", "REASONS"]

MAX_HYPOTHESES = 4  # live hypotheses (newest kept): verified loops to the older map before the tie-in

REASONS = {
    "map_poses_malformed": "a KeyframePoses message whose arrays differ in length (the whole message is refused)",
    "map_pose_unknown_keyframe": "a map pose for a keyframe id this node does not hold (skipped)",
    "map_pose_invalid": "a map pose with NaN/inf or a quaternion far from unit norm (skipped)",
    "map_pose_bad_covariance": "the newest keyframe's covariance is NaN/inf or not symmetric positive "
                               "semi-definite: the search uses proximity.max_radius_m",
    "hypothesis_bad_pose": "a verified loop whose relative pose or query pose is missing, NaN/inf or not "
                           "rigid: no hypothesis is made of it",
}


@dataclass
class _Hypothesis:
    """Where one verified loop to the older map puts today's odometry frame."""

    correction: np.ndarray  # T_map_odom
    anchor_xyz: np.ndarray  # odometry position of the loop's query keyframe
    match_id: int  # its group (as the backend's latest message has it) is where proposals come from
    left: int  # keyframes it still proposes for


class ProximityMap:
    """Map poses, groups and the tie-in state (module docstring)."""

    def __init__(self, cfg: ProximityConfig, stats, log, drop, session_first_id: int = 0,
                 hypothesis_keyframes: int = 0):
        self.cfg = cfg
        self.hypothesis_keyframes = int(hypothesis_keyframes)
        self.stats = stats
        self.log = log
        self.drop = drop
        self._lock = threading.Lock()
        self._grid = SpatialGrid(max(cfg.base_radius_m, 1.0))
        self.reset(session_first_id)

    def reset(self, session_first_id: int) -> None:
        """Forget every map pose (a start or a state load: the database's ids changed)."""
        with self._lock:
            self._first = int(session_first_id)
            self._grid = SpatialGrid(self._grid.cell_m)
            # older keyframes: id -> row of _placed, [x y z qx qy qz qw group] in the map (one array: compact)
            self._row: dict[int, int] = {}
            self._placed = np.zeros((0, 8), np.float64)
            self._hypotheses: deque[_Hypothesis] = deque(maxlen=MAX_HYPOTHESES)
            self._hypothesis_count = self._hypothesis_proposals = 0
            self._tied_group: int | None = None
            self._correction: np.ndarray | None = None  # T_map_odom of today's newest placed keyframe
            self._anchor_xyz: np.ndarray | None = None  # that keyframe's odometry position
            self._sigma = (0.0, 0.0)
            self._session_keyframes = 0
            self._until_tie_in = -1
            self._tie_ins = self._retractions = self._proposals = 0

    @property
    def session_first_id(self) -> int:
        return self._first

    @property
    def tied_in(self) -> bool:
        return self._tied_group is not None  # one reference read: no lock needed

    # ---------------------------------------------------------------- callback thread
    def update(self, ids, poses, groups, newest_id: int, newest_cov, held, odom_of) -> int:
        """One KeyframePoses message; returns how many poses were taken.

        ``held``: (n,) bool, the node holds keyframe ``ids[i]``; ``odom_of(id)``: that keyframe's
        odometry pose (None: it has none), asked for today's newest placed keyframes only.
        """
        ids = np.asarray(ids, np.int64).reshape(-1)
        poses = np.asarray(poses, np.float64)
        groups = np.asarray(groups, np.int64).reshape(-1)
        held = np.asarray(held, bool).reshape(-1)
        if poses.size != 7 * ids.size or groups.size != ids.size or held.size != ids.size:
            self.drop("map_poses_malformed", f"{ids.size} ids, {poses.size / 7:g} poses, {groups.size} groups")
            return 0
        poses = poses.reshape(-1, 7)
        unknown = int((~held).sum())
        if unknown:
            self.drop("map_pose_unknown_keyframe", f"{unknown} map poses for keyframes this node does not hold")
        ok = held & np.isfinite(poses).all(axis=1)
        norms = np.linalg.norm(poses[:, 3:], axis=1)
        ok &= np.abs(norms - 1.0) <= 0.01
        invalid = int((held & ~ok).sum())
        if invalid:
            self.drop("map_pose_invalid", f"{invalid} map poses with NaN/inf or a bad quaternion")
        older = ok & (ids < self._first)
        old_groups = set(groups[older].tolist())
        newest_today = None  # (id, map pose, odometry pose, group)
        today = np.flatnonzero(ok & (ids >= self._first))
        for i in today[np.argsort(-ids[today], kind="stable")][:8]:  # newest first; a few without odometry at most
            odom = odom_of(int(ids[i]))
            if odom is not None:
                newest_today = (int(ids[i]), as_pose(poses[i], quat_tolerance=QUAT_TOLERANCE), odom, int(groups[i]))
                break
        taken = int(ok.sum())
        older_rows = [(int(ids[i]), as_pose(poses[i], quat_tolerance=QUAT_TOLERANCE), int(groups[i]))
                      for i in np.flatnonzero(older)]
        sigma = None
        if newest_today is not None and newest_today[0] == int(newest_id):
            try:
                sxy, syaw = horizontal_sigma(newest_cov)
                sigma = (sxy, syaw)
            except BadUncertainty as exc:
                self.drop("map_pose_bad_covariance", str(exc))
                sigma = (math.inf, 0.0)
        with self._lock:
            for kid, pose, g in older_rows:
                self._grid.set(kid, float(pose[0]), float(pose[1]))
                self._place(kid, pose, g)
            was = self._tied_group
            if newest_today is None:
                return taken
            kid, pose, odom, g = newest_today
            self._correction = pose_to_matrix(pose) @ np.linalg.inv(pose_to_matrix(odom))
            self._anchor_xyz = np.asarray(odom[:3], np.float64)
            if sigma is not None:
                self._sigma = sigma
            self._tied_group = g if g in old_groups else None
            if self._tied_group is not None and was is None:
                self._hypotheses.clear()  # the backend's tie replaces them
                self._tie_ins += 1
                if self._until_tie_in < 0:
                    self._until_tie_in = self._session_keyframes
                self.log.info(f"session tied into the older map at keyframe {kid} "
                              f"({self._session_keyframes} keyframes into the session): proximity proposals on")
            elif self._tied_group is None and was is not None:
                self._retractions += 1
                self.log.warning(f"the backend no longer ties keyframe {kid} to the older map (a segment split): "
                                 "proximity proposals off until it is tied again")
        return taken

    def _place(self, kid: int, pose: np.ndarray, group: int) -> None:
        """Lock held: an older keyframe's map pose and group."""
        row = self._row.get(kid)
        if row is None:
            row = len(self._row)
            if row == len(self._placed):
                grown = np.zeros((max(64, 2 * row), 8), np.float64)
                grown[:row] = self._placed
                self._placed = grown
            self._row[kid] = row
        self._placed[row, :7] = pose
        self._placed[row, 7] = group

    # ---------------------------------------------------------------- verification thread
    def hypothesise(self, match_id: int, query_odom_pose, T_match_query, metric: bool = True) -> bool:
        """A verified loop from today's keyframe (its odometry pose) to older keyframe ``match_id``
        (module docstring); True when it became a hypothesis. ``metric`` False: a monocular loop, whose
        translation is a direction only."""
        if self.hypothesis_keyframes <= 0 or self._tied_group is not None:
            return False
        try:
            if query_odom_pose is None or T_match_query is None:
                raise ValueError("no pose")
            odom = pose_to_matrix(as_pose(query_odom_pose, quat_tolerance=QUAT_TOLERANCE))
            rel = as_rigid(T_match_query, "T_match_query")
        except ValueError as exc:
            self.drop("hypothesis_bad_pose", f"loop to keyframe {match_id}: {exc}")
            return False
        if not metric:
            rel[:3, 3] = 0.0
        with self._lock:
            row = self._row.get(int(match_id))
            if row is None or self._tied_group is not None:
                return False  # the backend has not placed it (yet): nothing to anchor to
            placed = self._placed[row]
            T_map_match = pose_to_matrix(placed[:7])
            self._hypotheses.append(_Hypothesis(T_map_match @ rel @ np.linalg.inv(odom), odom[:3, 3].copy(),
                                                int(match_id), self.hypothesis_keyframes))
            self._hypothesis_count += 1
        return True

    # ---------------------------------------------------------------- worker thread
    def propose(self, odom_pose, exclude=()) -> list[int]:
        """Older keyframes near a new keyframe (its odometry pose), nearest first; [] when neither tied in
        nor a live hypothesis.

        Called once per keyframe (it counts the session's keyframes for ``keyframes_until_tie_in``).
        """
        with self._lock:
            self._session_keyframes += 1
            if odom_pose is None:
                return []
            skip = set(int(e) for e in exclude)
            if self._tied_group is not None and self._correction is not None:
                sxy, syaw = self._sigma
                out = self._nearby(self._correction, odom_pose, self._anchor_xyz, self._tied_group, sxy, syaw, skip,
                                   self.cfg.max_per_keyframe)
                self._proposals += len(out)
                return out
            out = []
            for h in reversed(self._hypotheses):  # newest first
                room = self.cfg.max_per_keyframe - len(out)
                if room > 0:
                    group = int(self._placed[self._row[h.match_id], 7])  # group labels may change
                    got = self._nearby(h.correction, odom_pose, h.anchor_xyz, group, 0.0, 0.0, skip, room)
                    out += got
                    skip.update(got)
                h.left -= 1
            self._hypotheses = deque((h for h in self._hypotheses if h.left > 0), maxlen=MAX_HYPOTHESES)
            self._proposals += len(out)
            self._hypothesis_proposals += len(out)
        return out

    def _nearby(self, correction, odom_pose, anchor_xyz, group: int, sxy: float, syaw: float, skip: set,
                limit: int) -> list[int]:
        """Lock held: the group's older keyframes near ``correction * odom_pose``, nearest first."""
        T = correction @ pose_to_matrix(odom_pose)
        travelled = float(np.linalg.norm(np.asarray(odom_pose[:3]) - anchor_xyz))
        r = search_radius(self.cfg, sxy, travelled)
        ids, d = self._grid.within(float(T[0, 3]), float(T[1, 3]), r)
        if not ids.size:
            return []
        rows = np.array([self._row[int(k)] for k in ids], np.int64)
        keep = (self._placed[rows, 7] == group) & np.array([int(k) not in skip for k in ids], bool)
        ids, d, rows = ids[keep], d[keep], rows[keep]
        yaws = np.degrees(yaw_from_quat(self._placed[rows, 3:7])) if rows.size else np.zeros(0)
        query_yaw = math.degrees(math.atan2(T[1, 0], T[0, 0]))
        return select_nearby(ids, d, yaws, query_yaw, self.cfg, syaw).tolist()[:limit]

    def view(self) -> dict:
        with self._lock:
            return {"tied_in": self._tied_group is not None, "keyframes_until_tie_in": self._until_tie_in,
                    "tie_ins": self._tie_ins, "tie_retractions": self._retractions, "proposals": self._proposals,
                    "hypotheses": self._hypothesis_count, "hypothesis_proposals": self._hypothesis_proposals,
                    "older_keyframes_placed": len(self._grid), "session_keyframes": self._session_keyframes}
