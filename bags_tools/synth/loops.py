"""Loop-closure edges of a synthetic route from its ground truth (for tests and benchmarks of a backend).

A true loop joins a keyframe (query) to the nearest earlier keyframe (match)
within ``radius_m`` and ``max_yaw_deg`` that is at least ``min_separation``
keyframes older; its measurement is the ground-truth ``T_match_query`` with
Gaussian noise of the stated covariance (ROS order x y z rot_x rot_y rot_z,
about the query's body axes), i.e. what a geometric verifier would report.
A wrong loop joins a query to a random far-away keyframe but claims the
same confident covariance and a plausible small relative pose.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from airloop_core.geometry import matrix_to_pose, pose_to_matrix, relative_pose

__all__ = ["LoopEdge", "true_loops", "wrong_loops"]


class LoopEdge(NamedTuple):
    query: int  # keyframe index (newer)
    match: int  # keyframe index (older)
    relative_pose_match_query: np.ndarray  # (7,)
    covariance: np.ndarray  # (6, 6) ROS order
    correct: bool


def _yaw_deg(pose7) -> float:
    return float(np.rad2deg(2 * np.arctan2(pose7[5], pose7[6])))


def _perturb(rel: np.ndarray, sigmas: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``rel * Exp(xi)`` with xi ~ N(0, diag(sigmas^2)) in ROS order (small-angle rotation)."""
    xi = rng.standard_normal(6) * sigmas
    r = xi[3:]
    th = float(np.linalg.norm(r))
    K = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    R = np.eye(3) + (np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * K @ K if th > 1e-12 else K)
    D = np.eye(4)
    D[:3, :3], D[:3, 3] = R, xi[:3]
    return matrix_to_pose(pose_to_matrix(rel) @ D)


def _covariance(sigma_m: float, sigma_deg: float) -> np.ndarray:
    return np.diag([sigma_m ** 2] * 3 + [np.deg2rad(sigma_deg) ** 2] * 3)


def true_loops(gt_poses, rng: np.random.Generator, radius_m: float = 3.0, max_yaw_deg: float = 30.0,
               min_separation: int = 20, sigma_m: float = 0.05, sigma_deg: float = 1.0) -> list[LoopEdge]:
    """At most one true loop per query keyframe (its nearest earlier revisit), in query order."""
    gt = np.asarray(gt_poses, dtype=np.float64)
    cov = _covariance(sigma_m, sigma_deg)
    sig = np.sqrt(np.diag(cov))
    out = []
    for q in range(min_separation + 1, len(gt)):
        d = np.linalg.norm(gt[: q - min_separation, :3] - gt[q, :3], axis=1)
        m = int(np.argmin(d))
        if d[m] >= radius_m:
            continue
        rel = relative_pose(gt[m], gt[q])
        if abs(_yaw_deg(rel)) > max_yaw_deg:
            continue
        out.append(LoopEdge(q, m, _perturb(rel, sig, rng), cov, True))
    return out


def wrong_loops(gt_poses, n: int, rng: np.random.Generator, min_distance_m: float = 10.0,
                min_separation: int = 20, sigma_m: float = 0.05, sigma_deg: float = 1.0) -> list[LoopEdge]:
    """``n`` false loops: each query claims a small, confident offset to a keyframe that is really
    at least ``min_distance_m`` away (a perceptual alias), sorted by query."""
    gt = np.asarray(gt_poses, dtype=np.float64)
    cov = _covariance(sigma_m, sigma_deg)
    out: list[LoopEdge] = []
    tries = 0
    while len(out) < n and tries < 100 * max(n, 1):
        tries += 1
        q = int(rng.integers(min_separation + 1, len(gt)))
        m = int(rng.integers(0, q - min_separation))
        if np.linalg.norm(gt[q, :3] - gt[m, :3]) < min_distance_m:
            continue
        yaw = np.deg2rad(rng.uniform(-20, 20))
        claimed = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0, 0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
        out.append(LoopEdge(q, m, claimed, cov, False))
    if len(out) < n:
        raise ValueError(f"could not place {n} wrong loops at least {min_distance_m} m apart on this route")
    return sorted(out, key=lambda e: e.query)
