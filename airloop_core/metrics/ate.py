"""Absolute trajectory error (ATE): RMSE of positions after a rigid alignment.

The field's standard (Sturm et al., TUM RGB-D benchmark; ``evo_ape`` with
``--align``): find the rotation R and translation t (no scale: SE(3)) that
minimise ``sum |gt_i - (R est_i + t)|^2`` in closed form (Umeyama 1991, the
SVD solution of Horn's absolute orientation problem), then report the RMSE of
the remaining position differences. Trajectories are matched index by index:
associate them by stamp first (:func:`associate`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["ATEResult", "associate", "ate", "umeyama_alignment"]


class ATEResult(NamedTuple):
    """``rmse``/``mean``/``median``/``max`` of the aligned position errors (metres);
    ``errors`` (n,); ``rotation`` (3, 3) and ``translation`` (3,) map est -> gt."""

    rmse: float
    mean: float
    median: float
    max: float
    errors: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray


def _positions(a, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] not in (3, 7):
        raise ValueError(f"{name} must be (n, 3) positions or (n, 7) poses, got shape {arr.shape}")
    arr = arr[:, :3]
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN/inf positions")
    return arr


def umeyama_alignment(source, target, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising ``sum |target_i - (s R source_i + t)|^2``; s = 1 unless ``with_scale``.

    ``source``/``target``: (n, 3) with n >= 3 points that are not all collinear
    (ValueError otherwise: the rotation about their line would be arbitrary).
    """
    src = _positions(source, "source")
    dst = _positions(target, "target")
    if src.shape != dst.shape:
        raise ValueError(f"source and target differ in shape: {src.shape} vs {dst.shape}")
    n = len(src)
    if n < 3:
        raise ValueError(f"alignment needs at least 3 points, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / n
    u, d, vt = np.linalg.svd(cov)
    if d[1] <= 1e-12 * max(d[0], 1e-300):
        raise ValueError("alignment is degenerate: the points are (nearly) collinear or coincident")
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0  # a reflection would fit better; the best proper rotation flips the weakest axis
    rot = u @ sign @ vt
    scale = 1.0
    if with_scale:
        var_s = float((xs ** 2).sum() / n)
        scale = float(np.trace(np.diag(d) @ sign) / var_s)
    trans = mu_d - scale * rot @ mu_s
    return rot, trans, scale


def ate(estimate, ground_truth, align: bool = True) -> ATEResult:
    """ATE of ``estimate`` against ``ground_truth`` (matched rows, (n, 3) or (n, 7)).

    ``align=True`` (the standard) applies the best SE(3) alignment first;
    ``align=False`` compares the raw positions (both already in one frame).
    """
    est = _positions(estimate, "estimate")
    gt = _positions(ground_truth, "ground_truth")
    if est.shape != gt.shape:
        raise ValueError(f"estimate and ground_truth differ in length: {len(est)} vs {len(gt)} rows")
    if len(est) == 0:
        raise ValueError("ATE of empty trajectories")
    if align:
        rot, trans, _ = umeyama_alignment(est, gt)
    else:
        rot, trans = np.eye(3), np.zeros(3)
    err = np.linalg.norm(gt - (est @ rot.T + trans), axis=1)
    return ATEResult(float(np.sqrt(np.mean(err ** 2))), float(err.mean()), float(np.median(err)),
                     float(err.max()), err, rot, trans)


def associate(stamps_a, stamps_b, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ia, ib) matching each stamp of ``a`` to the nearest of ``b`` within ``max_diff`` s.

    Each stamp of ``b`` is used at most once (greedy by increasing difference,
    as the TUM tools do); pairs are returned in the order of ``a``.
    """
    a = np.asarray(stamps_a, dtype=np.float64).ravel()
    b = np.asarray(stamps_b, dtype=np.float64).ravel()
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("stamps contain NaN/inf")
    if not max_diff >= 0:
        raise ValueError(f"max_diff must be >= 0 s, got {max_diff!r}")
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(b, kind="stable")
    bs = b[order]
    pos = np.searchsorted(bs, a)
    cand = []
    for i, p in enumerate(pos):
        for j in (p - 1, p):
            if 0 <= j < len(bs) and abs(bs[j] - a[i]) <= max_diff:
                cand.append((abs(bs[j] - a[i]), i, int(order[j])))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    ia = np.array([p[0] for p in pairs], dtype=np.int64)
    ib = np.array([p[1] for p in pairs], dtype=np.int64)
    return ia, ib
