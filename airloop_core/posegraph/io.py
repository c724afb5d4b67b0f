"""Files of the backend: TUM trajectories and g2o pose graphs, written atomically.

TUM (the TUM RGB-D benchmark, read by ``evo``): one line per pose,
``stamp x y z qx qy qz qw``, stamps in seconds.

g2o (``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``, as g2o and ``gtsam.readG2o`` read
it): an edge's information matrix is written as its upper triangle in g2o's
order (x y z then rotation), i.e. the inverse of the ROS-order covariance.
Robust kernels are not part of the format; the file keeps the Gaussian part.

A session folder (what the backend writes, what a later session starts from) holds
:data:`SESSION_FILES`, each written atomically, then :data:`MANIFEST` (their sizes and
SHA-256) last: a set torn by a crash between two files is refused on reading.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from airloop_core.atomic import atomic_write_text

from .covariance import check_covariance

__all__ = ["MANIFEST", "SESSION_FILES", "read_g2o", "read_session", "read_tum", "write_g2o", "write_session",
           "write_tum"]

MANIFEST = "manifest.json"
SESSION_FILES = ("pose_graph.g2o", "trajectory.tum", "odometry.tum")


def _poses(poses, n: int, name: str = "poses") -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.shape != (n, 7):
        raise ValueError(f"{name} must be ({n}, 7) [x y z qx qy qz qw], got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contain NaN/inf")
    return p


def write_tum(path, stamps, poses) -> Path:
    """Write ``stamp x y z qx qy qz qw`` lines to ``path`` (atomically); returns the path."""
    s = np.asarray(stamps, dtype=np.float64).ravel()
    p = _poses(poses, len(s))
    if not np.all(np.isfinite(s)):
        raise ValueError("stamps contain NaN/inf")
    lines = [f"{t:.9f} " + " ".join(f"{v:.9g}" for v in row) for t, row in zip(s, p)]
    atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))
    return Path(path)


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (n,), poses (n, 7)) of a TUM file; '#' lines are comments."""
    rows = []
    for k, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{k}: a TUM line has 8 numbers, got {len(parts)}")
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            raise ValueError(f"{path}:{k}: not a number in {line!r}") from None
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    return arr[:, 0].copy(), arr[:, 1:].copy()


def write_g2o(path, vertex_ids, poses, edges) -> Path:
    """Write a g2o SE(3) graph atomically.

    ``vertex_ids`` (n,) ints, ``poses`` (n, 7); ``edges``: iterable of
    ``(id_from, id_to, pose7 T_from_to, covariance 6x6 in ROS order)``.
    """
    ids = [int(i) for i in np.asarray(vertex_ids).ravel()]
    p = _poses(poses, len(ids))
    out = [f"VERTEX_SE3:QUAT {i} " + " ".join(f"{v:.12g}" for v in row) for i, row in zip(ids, p)]
    iu = np.triu_indices(6)
    known = set(ids)
    for a, b, rel, cov in edges:
        if int(a) not in known or int(b) not in known:
            raise ValueError(f"edge {a} -> {b} names a vertex not in the graph")
        rel = _poses(np.asarray(rel, dtype=np.float64).reshape(1, 7), 1, "edge pose")[0]
        info = np.linalg.inv(check_covariance(cov, f"edge {a} -> {b} covariance"))
        info = 0.5 * (info + info.T)
        out.append(f"EDGE_SE3:QUAT {int(a)} {int(b)} " + " ".join(f"{v:.12g}" for v in rel) + " "
                   + " ".join(f"{v:.12g}" for v in info[iu]))
    atomic_write_text(path, "\n".join(out) + "\n")
    return Path(path)


def read_g2o(path) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, np.ndarray, np.ndarray]]]:
    """(vertex ids (n,) int64, poses (n, 7), edges [(from, to, pose7, ROS-order covariance)]) of a
    g2o SE(3) file as :func:`write_g2o` writes it (other element types are refused, naming the line)."""
    ids, poses, edges = [], [], []
    iu = np.triu_indices(6)
    for k, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        try:
            nums = [float(v) for v in parts[1:]]
        except ValueError:
            raise ValueError(f"{path}:{k}: not a number in {line[:200]!r}") from None
        if tag == "VERTEX_SE3:QUAT":
            if len(nums) != 8:
                raise ValueError(f"{path}:{k}: VERTEX_SE3:QUAT has an id and 7 numbers, got {len(nums)} numbers")
            ids.append(int(nums[0]))
            poses.append(nums[1:])
        elif tag == "EDGE_SE3:QUAT":
            if len(nums) != 2 + 7 + 21:
                raise ValueError(f"{path}:{k}: EDGE_SE3:QUAT has 2 ids, 7 pose and 21 information numbers, "
                                 f"got {len(nums)}")
            info = np.zeros((6, 6))
            info[iu] = nums[9:]
            info = info + np.triu(info, 1).T
            try:
                cov = check_covariance(np.linalg.inv(info), f"{path}:{k}: edge covariance")
            except np.linalg.LinAlgError:
                raise ValueError(f"{path}:{k}: edge information matrix is singular") from None
            edges.append((int(nums[0]), int(nums[1]), np.asarray(nums[2:9]), cov))
        else:
            raise ValueError(f"{path}:{k}: unsupported g2o element {tag[:40]!r} (only SE(3) vertices and edges)")
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: a vertex id appears twice")
    known = set(ids)
    for a, b, _, _ in edges:
        if a not in known or b not in known:
            raise ValueError(f"{path}: edge {a} -> {b} names a vertex that is not in the file")
    p = _poses(np.asarray(poses, dtype=np.float64).reshape(-1, 7), len(ids), f"{path} vertex poses")
    return np.asarray(ids, dtype=np.int64), p, edges


def _digest(path: Path) -> dict:
    data = path.read_bytes()
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def write_session(folder, ids, stamps, poses, odometry, edges) -> Path:
    """A session folder (module docstring): the g2o graph of ``ids``/``poses``/``edges``, the
    optimised (``poses``) and raw (``odometry``) keyframe trajectories as TUM, the manifest."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    write_g2o(out / "pose_graph.g2o", ids, poses, edges)
    write_tum(out / "trajectory.tum", stamps, poses)
    write_tum(out / "odometry.tum", stamps, odometry)
    atomic_write_text(out / MANIFEST, json.dumps({name: _digest(out / name) for name in SESSION_FILES}, indent=1))
    return out


def read_session(folder):
    """(ids, stamps, poses, edges, odometry) of a session folder, checked against its manifest
    (when there is one: older folders have none) and across its files; ``ValueError`` naming what
    does not fit."""
    folder = Path(folder)
    for name in SESSION_FILES:
        if not (folder / name).is_file():
            raise ValueError(f"session {folder}: {name} is missing")
    if (folder / MANIFEST).is_file():
        try:
            manifest = json.loads((folder / MANIFEST).read_text())
        except ValueError as e:
            raise ValueError(f"session {folder}: {MANIFEST} is not JSON ({e})") from None
        for name in SESSION_FILES:
            if not isinstance(manifest, dict) or manifest.get(name) != _digest(folder / name):
                raise ValueError(f"session {folder}: {name} does not match {MANIFEST} (a write torn by a crash?)")
    ids, poses, edges = read_g2o(folder / "pose_graph.g2o")
    stamps, opt = read_tum(folder / "trajectory.tum")
    odo_stamps, odo = read_tum(folder / "odometry.tum")
    if len(stamps) != len(ids) or not np.array_equal(stamps, odo_stamps):
        raise ValueError(f"session {folder}: pose_graph.g2o has {len(ids)} keyframes, trajectory.tum {len(stamps)}, "
                         f"odometry.tum {len(odo_stamps)} (or other stamps)")
    if not np.allclose(opt, poses, atol=1e-6):
        raise ValueError(f"session {folder}: trajectory.tum and pose_graph.g2o disagree on the poses")
    return ids, stamps, poses, edges, odo
