"""Files of the backend: TUM trajectories and g2o pose graphs, written atomically.

TUM (the TUM RGB-D benchmark, read by ``evo``): one line per pose,
``stamp x y z qx qy qz qw``, stamps in seconds.

g2o (``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``, as g2o and ``gtsam.readG2o`` read
it): an edge's information matrix is written as its upper triangle in g2o's
order (x y z then rotation), i.e. the inverse of the ROS-order covariance.
Robust kernels are not part of the format; the file keeps the Gaussian part.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from airloop_core.atomic import atomic_write_text

from .covariance import check_covariance

__all__ = ["read_tum", "write_g2o", "write_tum"]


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
