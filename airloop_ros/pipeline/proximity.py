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

Bad input is counted per reason (``dropped.<reason>`` through ``drop``) and never raises into
the callback: :data:`REASONS`.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from airloop_core.geometry import QUAT_TOLERANCE, as_pose, pose_to_matrix, yaw_from_quat
from airloop_core.proximity import BadUncertainty, ProximityConfig, horizontal_sigma, search_radius, select_nearby
from airloop_core.spatial_grid import SpatialGrid

__all__ = ["ProximityMap", "REASONS"]

REASONS = {
    "map_poses_malformed": "a KeyframePoses message whose arrays differ in length (the whole message is refused)",
    "map_pose_unknown_keyframe": "a map pose for a keyframe id this node does not hold (skipped)",
    "map_pose_invalid": "a map pose with NaN/inf or a quaternion far from unit norm (skipped)",
    "map_pose_bad_covariance": "the newest keyframe's covariance is NaN/inf or not symmetric positive "
                               "semi-definite: the search uses proximity.max_radius_m",
}


class ProximityMap:
    """Map poses, groups and the tie-in state (module docstring)."""

    def __init__(self, cfg: ProximityConfig, stats, log, drop, session_first_id: int = 0):
        self.cfg = cfg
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
            self._yaw: dict[int, float] = {}  # older keyframes: heading in the map, degrees
            self._group: dict[int, int] = {}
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
                self._yaw[kid] = math.degrees(yaw_from_quat(pose[3:]))
                self._group[kid] = g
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

    # ---------------------------------------------------------------- worker thread
    def propose(self, odom_pose, exclude=()) -> list[int]:
        """Older keyframes near a new keyframe (its odometry pose), nearest first; [] when not tied in.

        Called once per keyframe (it counts the session's keyframes for ``keyframes_until_tie_in``).
        """
        with self._lock:
            self._session_keyframes += 1
            if self._tied_group is None or odom_pose is None or self._correction is None:
                return []
            T = self._correction @ pose_to_matrix(odom_pose)
            travelled = float(np.linalg.norm(np.asarray(odom_pose[:3]) - self._anchor_xyz))
            sxy, syaw = self._sigma
            r = search_radius(self.cfg, sxy, travelled)
            ids, d = self._grid.within(float(T[0, 3]), float(T[1, 3]), r)
            group = self._tied_group
            skip = set(int(e) for e in exclude)
            keep = np.array([self._group.get(int(k)) == group and int(k) not in skip for k in ids], bool)
            ids, d = ids[keep] if ids.size else ids, d[keep] if ids.size else d
            yaws = np.array([self._yaw[int(k)] for k in ids])
            query_yaw = math.degrees(math.atan2(T[1, 0], T[0, 0]))
            out = select_nearby(ids, d, yaws, query_yaw, self.cfg, syaw).tolist()
            self._proposals += len(out)
        return out

    def view(self) -> dict:
        with self._lock:
            return {"tied_in": self._tied_group is not None, "keyframes_until_tie_in": self._until_tie_in,
                    "tie_ins": self._tie_ins, "tie_retractions": self._retractions, "proposals": self._proposals,
                    "older_keyframes_placed": len(self._grid), "session_keyframes": self._session_keyframes}
