"""Files of the backend: TUM trajectories and g2o pose graphs, written atomically.

TUM (the TUM RGB-D benchmark, read by ``evo``): one line per pose,
``stamp x y z qx qy qz qw``, stamps in seconds.

g2o (``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``, as g2o and ``gtsam.readG2o`` read
it): an edge's information matrix is written as its upper triangle in g2o's
order (x y z then rotation), i.e. the inverse of the ROS-order covariance.
Robust kernels are not part of the format; the file keeps the Gaussian part.

A session folder (what the backend writes, what a later session starts from) holds
:data:`SESSION_FILES` and one ``trajectory_segment_<k>.tum`` per connected segment, each
written atomically, then :data:`MANIFEST` (their sizes and SHA-256) last: a set torn by a
crash between two files is refused on reading. Segments that no loop ties together have
no common frame, so one TUM file of all of them misleads evo's aligned APE: each gets a file
of its own (k = 0, 1, ... in the order of their first keyframes), ``trajectory.tum`` is the
one holding the newest keyframe (the map the robot is in now), and the whole graph lives in
``pose_graph.g2o`` and ``odometry.tum`` (every keyframe's stamp), which a later session loads.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np

from airloop_core.atomic import atomic_write_text, remove_stale_temporaries

from .covariance import check_covariance

__all__ = ["MANIFEST", "SEGMENT_GLOB", "SESSION_FILES", "read_g2o", "read_session", "read_tum", "segment_files",
           "segment_name", "write_g2o", "write_session", "write_tum"]

MANIFEST = "manifest.json"
SESSION_FILES = ("pose_graph.g2o", "trajectory.tum", "odometry.tum")
SEGMENT_GLOB = "trajectory_segment_*.tum"
_SEGMENT_RE = re.compile(r"trajectory_segment_(0|[1-9][0-9]*)\.tum\Z")


def segment_name(k: int) -> str:
    """File name of connected segment ``k`` of a session folder."""
    return f"trajectory_segment_{int(k)}.tum"


def segment_files(folder) -> list[Path]:
    """The ``trajectory_segment_<k>.tum`` files in ``folder``, by k."""
    folder = Path(folder)
    try:
        names = [(int(m.group(1)), n) for n in os.listdir(folder) if (m := _SEGMENT_RE.match(n))]
    except FileNotFoundError:
        return []
    return [folder / n for _, n in sorted(names)]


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


def _segments(groups, n: int) -> list[np.ndarray]:
    """Keyframe indices of each connected segment, ordered by their first keyframe."""
    g = np.zeros(n, dtype=np.int64) if groups is None else np.asarray(groups).ravel()
    if len(g) != n:
        raise ValueError(f"groups must have one entry per keyframe ({n}), got {len(g)}")
    _, first = np.unique(g, return_index=True)
    return [np.flatnonzero(g == g[i]) for i in sorted(first)]


def write_session(folder, ids, stamps, poses, odometry, edges, groups=None) -> Path:
    """A session folder (module docstring): the g2o graph of ``ids``/``poses``/``edges``, the raw
    (``odometry``) keyframe trajectory, the optimised (``poses``) one per connected segment
    (``groups``: per keyframe its segment's label, e.g. :meth:`PoseGraph.groups`; None: one), the
    manifest. Segment files of an earlier write that this one does not produce are removed before
    the manifest, which lists exactly this write's files."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    st = np.asarray(stamps, dtype=np.float64).ravel()
    p = _poses(poses, len(st))
    segs = _segments(groups, len(st))
    write_g2o(out / "pose_graph.g2o", ids, p, edges)
    newest = next((s for s in segs if s[-1] == len(st) - 1), np.arange(0))
    write_tum(out / "trajectory.tum", st[newest], p[newest])
    write_tum(out / "odometry.tum", st, odometry)
    names = [segment_name(k) for k in range(len(segs))]
    for name, s in zip(names, segs):
        write_tum(out / name, st[s], p[s])
    # A reader trusting the manifest never mixes writes; one globbing the folder must not find
    # the higher-numbered segments of an earlier, more fragmented write either.
    for old in segment_files(out):
        if old.name not in names and (old.is_symlink() or old.is_file()):
            old.unlink(missing_ok=True)
            remove_stale_temporaries(old)
    listed = list(SESSION_FILES) + names
    atomic_write_text(out / MANIFEST, json.dumps({name: _digest(out / name) for name in listed}, indent=1))
    return out


def _check_part(folder: Path, name: str, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Indices of ``name``'s keyframes among the session's (stamps increase); ValueError where
    a stamp is not a keyframe's or a pose disagrees with pose_graph.g2o."""
    st, p = read_tum(folder / name)
    idx = np.searchsorted(stamps, st)
    if np.any(idx >= len(stamps)) or not np.array_equal(stamps[np.minimum(idx, len(stamps) - 1)], st):
        raise ValueError(f"session {folder}: {name} has stamps that are not keyframes of odometry.tum")
    if not np.allclose(p, poses[idx], atol=1e-6):
        raise ValueError(f"session {folder}: {name} and pose_graph.g2o disagree on the poses")
    return idx


def read_session(folder):
    """(ids, stamps, poses, edges, odometry) of a session folder, checked against its manifest
    (when there is one: older folders have none) and across its files; ``ValueError`` naming what
    does not fit. Poses come from pose_graph.g2o, stamps from odometry.tum: ``trajectory.tum``
    holds only one connected segment (in older folders: every keyframe)."""
    folder = Path(folder)
    for name in SESSION_FILES:
        if not (folder / name).is_file():
            raise ValueError(f"session {folder}: {name} is missing")
    segments = [f.name for f in segment_files(folder)]
    if (folder / MANIFEST).is_file():
        try:
            manifest = json.loads((folder / MANIFEST).read_text())
        except ValueError as e:
            raise ValueError(f"session {folder}: {MANIFEST} is not JSON ({e})") from None
        if not isinstance(manifest, dict):
            raise ValueError(f"session {folder}: {MANIFEST} is not a JSON object")
        for name in list(SESSION_FILES) + [n for n in manifest if _SEGMENT_RE.match(n)]:
            if not (folder / name).is_file() or manifest.get(name) != _digest(folder / name):
                raise ValueError(f"session {folder}: {name} does not match {MANIFEST} (a write torn by a crash?)")
        for name in segments:
            if name not in manifest:
                raise ValueError(f"session {folder}: {name} is not in {MANIFEST} (left by another write?)")
    ids, poses, edges = read_g2o(folder / "pose_graph.g2o")
    stamps, odo = read_tum(folder / "odometry.tum")
    if len(stamps) != len(ids) or np.any(np.diff(stamps) <= 0):
        raise ValueError(f"session {folder}: pose_graph.g2o has {len(ids)} keyframes, odometry.tum {len(stamps)} "
                         "(or stamps that do not increase)")
    _check_part(folder, "trajectory.tum", stamps, poses)
    seen = [_check_part(folder, name, stamps, poses) for name in segments]
    if seen and not np.array_equal(np.sort(np.concatenate(seen)), np.arange(len(ids))):
        raise ValueError(f"session {folder}: the {SEGMENT_GLOB} files do not hold every keyframe exactly once")
    return ids, stamps, poses, edges, odo
