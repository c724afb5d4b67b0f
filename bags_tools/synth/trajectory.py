"""Camera routes through a place: roads (dense polylines) -> legs -> timed planar poses.

A route is a list of legs, each driving along one road (a closed loop or an
open lane) in a direction, from a phase, for a number of laps, with a lateral
offset. Consecutive legs are joined by straight transits. The camera turns on
the spot wherever the heading changes, so position and heading are both
continuous and the heading is always the direction of travel (plus a slow
look-around sway added when poses are sampled).

Progress along a route counts metres driven plus ``TURN_RADIUS_M`` metres per
radian turned on the spot; frames are sampled at uniform progress, so a route
keeps its shape whatever the number of frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from airloop_core.geometry import wrap_angle_rad

SPACING_M = 0.1  # dense polyline spacing
TURN_RADIUS_M = 1.0  # progress per radian turned on the spot


@dataclass(frozen=True)
class Road:
    """A drivable centre line: ``points`` (n, 2) metres at ~SPACING_M apart."""

    name: str
    points: np.ndarray
    closed: bool

    @property
    def length(self) -> float:
        seg = np.diff(self.points, axis=0)
        total = float(np.hypot(seg[:, 0], seg[:, 1]).sum())
        if self.closed:
            total += float(np.hypot(*(self.points[0] - self.points[-1])))
        return total


@dataclass(frozen=True)
class Leg:
    """Drive ``laps`` times the road ``road`` (open roads: once, end to end).

    direction +1 follows the road's point order, -1 the reverse; ``phase`` in
    [0, 1) is where on a closed road the leg starts (fraction of its length);
    ``offset`` shifts the leg sideways, metres to the left of travel.
    """

    road: str
    direction: int = 1
    phase: float = 0.0
    laps: float = 1.0
    offset: float = 0.0


def resample_polyline(points: np.ndarray, spacing: float = SPACING_M, closed: bool = False) -> np.ndarray:
    """Points at uniform arc-length ``spacing`` along a polyline (closed: back to the start)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise ValueError(f"polyline must be (n>=2, 2), got shape {pts.shape}")
    if closed:
        pts = np.vstack([pts, pts[:1]])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(arc[-1] / spacing)), 1)
    s = np.linspace(0.0, arc[-1], n + 1)
    if closed:
        s = s[:-1]  # the closing point equals the first
    return np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], axis=1)


def _rotate(points: np.ndarray, centre, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    rel = points - np.asarray(centre, dtype=np.float64)
    return np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], axis=1) + centre


def ellipse_road(name: str, centre, rx: float, ry: float, angle: float = 0.0, wobble=(0.0, 0, 0.0)) -> Road:
    """Counter-clockwise loop r(θ) = (rx cosθ, ry sinθ)·(1 + a sin(kθ + φ)), wobble = (a, k, φ)."""
    th = np.linspace(0.0, 2 * np.pi, 2000, endpoint=False)
    a, k, ph = wobble
    r = 1.0 + a * np.sin(k * th + ph)
    pts = np.stack([centre[0] + rx * r * np.cos(th), centre[1] + ry * r * np.sin(th)], axis=1)
    return Road(name, resample_polyline(_rotate(pts, centre, angle), closed=True), True)


def eight_road(name: str, centre, ax: float, ay: float, angle: float = 0.0) -> Road:
    """Figure-eight (lemniscate of Gerono): x = ax sin t, y = ay sin t cos t."""
    t = np.linspace(0.0, 2 * np.pi, 2000, endpoint=False)
    pts = np.stack([centre[0] + ax * np.sin(t), centre[1] + ay * np.sin(t) * np.cos(t)], axis=1)
    return Road(name, resample_polyline(_rotate(pts, centre, angle), closed=True), True)


def rounded_rect_road(name: str, x0: float, y0: float, x1: float, y1: float, radius: float = 2.0) -> Road:
    """Counter-clockwise rectangle loop with circular corners of ``radius``."""
    if x1 - x0 <= 2 * radius or y1 - y0 <= 2 * radius:
        raise ValueError(f"rectangle {x0, y0, x1, y1} too small for corner radius {radius}")
    arcs = []
    corners = [(x1 - radius, y0 + radius, -np.pi / 2), (x1 - radius, y1 - radius, 0.0),
               (x0 + radius, y1 - radius, np.pi / 2), (x0 + radius, y0 + radius, np.pi)]
    for cx, cy, a0 in corners:
        a = np.linspace(a0, a0 + np.pi / 2, 40)
        arcs.append(np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a)], axis=1))
    return Road(name, resample_polyline(np.vstack(arcs), closed=True), True)


def line_road(name: str, *waypoints) -> Road:
    """Open lane through ``waypoints`` (x, y)."""
    return Road(name, resample_polyline(np.asarray(waypoints, dtype=np.float64)), False)


def _left_normals(points: np.ndarray, closed: bool) -> np.ndarray:
    if closed:
        tang = np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0)
    else:
        tang = np.gradient(points, axis=0)
    tang /= np.maximum(np.hypot(tang[:, 0], tang[:, 1]), 1e-12)[:, None]
    return np.stack([-tang[:, 1], tang[:, 0]], axis=1)


def leg_points(road: Road, leg: Leg) -> np.ndarray:
    """Dense positions (n, 2) of one leg, in driving order, offset sideways."""
    if leg.direction not in (1, -1):
        raise ValueError(f"leg direction must be +1 or -1, got {leg.direction!r}")
    pts = road.points
    normals = _left_normals(pts, road.closed)
    if road.closed:
        if leg.laps <= 0:
            raise ValueError(f"leg on {road.name!r} needs laps > 0, got {leg.laps}")
        n = len(pts)
        start = int(round((leg.phase % 1.0) * n))
        count = int(round(leg.laps * n)) + 1
        idx = (start + leg.direction * np.arange(count)) % n
    else:
        idx = np.arange(len(pts))
        if leg.direction < 0:
            idx = idx[::-1]
    # Left of travel flips with the direction of travel.
    return pts[idx] + leg.direction * leg.offset * normals[idx]


def route_path(roads: dict[str, Road], legs) -> np.ndarray:
    """Dense positions of a whole route: legs joined by straight transits."""
    parts: list[np.ndarray] = []
    for leg in legs:
        if leg.road not in roads:
            raise KeyError(f"route leg names unknown road {leg.road!r}; roads: {sorted(roads)}")
        pts = leg_points(roads[leg.road], leg)
        if parts:
            a, b = parts[-1][-1], pts[0]
            gap = float(np.hypot(*(b - a)))
            if gap > 1e-6:
                n = max(int(np.ceil(gap / SPACING_M)), 1)
                parts.append(a + (b - a) * (np.arange(1, n)[:, None] / n))
        parts.append(pts)
    if not parts:
        raise ValueError("a route needs at least one leg")
    return np.vstack(parts)


def keyframes(path: np.ndarray, turn_radius: float = TURN_RADIUS_M):
    """Turn-then-drive keyframes of a dense path.

    Returns (xy (m, 2), yaw (m,) unwrapped radians, progress (m,) strictly
    increasing): at every vertex the camera first turns on the spot from the
    incoming to the outgoing heading, then drives the segment.
    """
    seg = np.diff(path, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    keep = length > 1e-9
    seg, length = seg[keep], length[keep]
    starts = path[:-1][keep]
    if len(seg) == 0:
        raise ValueError("route has no length")
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    dturn = np.diff(heading)
    dturn = wrap_angle_rad(dturn)
    dturn[np.isclose(np.abs(dturn), np.pi)] = np.pi  # U-turns turn left, deterministically
    yaw = heading[0] + np.concatenate([[0.0], np.cumsum(dturn)])
    ends = starts + seg
    n = len(seg)
    # Sequence per segment i: (start_i, yaw_{i-1}) -turn-> (start_i, yaw_i) -drive-> (end_i, yaw_i).
    xy = np.empty((2 * n + 1, 2))
    yw = np.empty(2 * n + 1)
    inc = np.empty(2 * n + 1)
    xy[0], yw[0], inc[0] = starts[0], yaw[0], 0.0
    xy[1::2], yw[1::2] = starts, yaw
    inc[1::2] = turn_radius * np.abs(np.concatenate([[0.0], dturn]))
    xy[2::2], yw[2::2] = ends, yaw
    inc[2::2] = length
    keep_kf = np.concatenate([[True], inc[1:] > 1e-9])
    return xy[keep_kf], yw[keep_kf], np.cumsum(inc[keep_kf])


def sample_route(path: np.ndarray, n_frames: int, sway_deg: float = 10.0, sway_period_m: float = 23.0,
                 sway_phase: float = 0.0, z0: float = 1.2, bob_m: float = 0.05, bob_period_m: float = 7.0):
    """``n_frames`` planar camera poses at uniform progress along ``path``.

    yaw(p) = heading(p) + sway·sin(2πp/sway_period + phase); z(p) = z0 + bob·sin(2πp/bob_period).
    Returns (xyz (n, 3), yaw (n,) radians wrapped to [-π, π)).
    """
    if int(n_frames) < 2:
        raise ValueError(f"frames per environment must be >= 2, got {n_frames}")
    xy, yaw, prog = keyframes(path)
    p = np.linspace(0.0, prog[-1], int(n_frames))
    x = np.interp(p, prog, xy[:, 0])
    y = np.interp(p, prog, xy[:, 1])
    h = np.interp(p, prog, yaw) + np.deg2rad(sway_deg) * np.sin(2 * np.pi * p / sway_period_m + sway_phase)
    z = z0 + bob_m * np.sin(2 * np.pi * p / bob_period_m)
    return np.stack([x, y, z], axis=1), wrap_angle_rad(h)
