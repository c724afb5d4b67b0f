"""Surface IoU (sIoU, paper eq. 13): the visual overlap of two depth frames with their poses.

Conventions (optical camera poses, z-depth, pixel centres, K): :mod:`.depth_camera`.

Algorithm (one direction, source s -> target t):
  1. ``n_probes`` probe pixels on a regular grid of s (``probe_grid``) are
     back-projected with s's depth: ``X = (u - cx) Z / fx, Y = (v - cy) Z / fy``.
  2. They are moved into t's camera (``T_t^-1 T_s``) and projected; a probe is
     valid when s's depth there is finite and > 0, it lands in front of t
     (z > 0), inside t (nearest pixel), t's depth there is finite and > 0, and it
     is not occluded: ``z <= d_t + occlusion_tol`` (0.01 m). ``d_t`` is, with
     ``occlusion_lookup='max4'`` (default), the largest of the nearest sample and
     the 4 samples around the sub-pixel projection; ``'nearest'`` (the reference
     code) uses the nearest sample only, which on subsampled depth flags slanted
     surfaces as occluded (two TartanAir frames 7 cm apart: sIoU 0.94 at 640x480
     but 0.46 at 80x60 with 'nearest'; 0.99 at both with 'max4').
  3. ``Ax(s->t)`` = valid probes / all probes: the covisible fraction of s's
     screen. ``Ac(s->t)`` = fraction of t's ``cells_x x cells_y`` (16 x 12)
     grid cells hit by a valid probe: the covisible fraction of t's screen.

Paper eq. 13: ``sIoU = 1 / (A/A1 + A/A2 - 1)``, with ``A1/A``, ``A2/A`` the
covisible screen fractions of the two frames; in fractions a1, a2:
``sIoU = a1 a2 / (a1 + a2 - a1 a2)`` (0 when a1 = a2 = 0).

``mode='symmetric'`` (default) estimates each frame's fraction with both
estimators and averages them, which makes sIoU exactly symmetric:
``a1 = (Ax(a->b) + Ac(b->a)) / 2``, ``a2 = (Ax(b->a) + Ac(a->b)) / 2``.
``mode='reference'`` reproduces the authors' one-directional code:
``a1 = Ax(a->b)``, ``a2 = Ac(a->b)`` (not symmetric in a, b; half the cost).

Implementation: point maths in float32, written elementwise so a pair's value
does not depend on the batch it is computed in (siou(a, b) == siou(b, a)
bit-exactly). Pairs whose probe box lies outside the target frustum are
skipped, which is exact (they have no valid probe).
"""

from __future__ import annotations

import numpy as np

from ...geometry import as_pose, quat_to_matrix
from .depth_camera import intrinsics_matrix

__all__ = ["SIOU_MODES", "OCCLUSION_LOOKUPS", "probe_grid", "siou", "siou_batch"]

SIOU_MODES = ("symmetric", "reference")
OCCLUSION_LOOKUPS = ("nearest", "max4")


def probe_grid(h: int, w: int, n_probes: int = 1200):
    """Integer probe pixels ``(v, u)`` on a regular ``ny x nx`` grid, ``nx*ny ~ n_probes``.

    ``nx = round(sqrt(n_probes * w / h))``, ``ny = round(n_probes / nx)`` (clamped
    to the image), probes at the centres of equal strips:
    ``u_i = floor((i + 0.5) w / nx)``. 640x480 or 80x60 -> 40 x 30 = 1200 probes.
    """
    if n_probes < 1:
        raise ValueError(f"n_probes must be >= 1, got {n_probes}")
    nx = int(min(w, max(1, round(np.sqrt(n_probes * w / h)))))
    ny = int(min(h, max(1, round(n_probes / nx))))
    us = np.floor((np.arange(nx) + 0.5) * w / nx).astype(np.int64)
    vs = np.floor((np.arange(ny) + 0.5) * h / ny).astype(np.int64)
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    return vv.ravel(), uu.ravel()


def _valid_depth(d: np.ndarray) -> np.ndarray:
    return np.isfinite(d) & (d > 0)


def _max4_map(d: np.ndarray) -> np.ndarray:
    """(b, h, w): max of each pixel's 2x2 block ``[v..v+1, u..u+1]`` (edge-clamped), invalid -> -inf.

    Looking it up at ``(floor(v), floor(u))`` gives the largest of the 4 samples
    around a sub-pixel point (which include its nearest sample).
    """
    v = np.where(_valid_depth(d), d, np.float32(-np.inf)).astype(np.float32)
    m = v.copy()
    np.maximum(v[:, :, :-1], v[:, :, 1:], out=m[:, :, :-1])
    out = m.copy()
    np.maximum(m[:, :-1], m[:, 1:], out=out[:, :-1])
    return out


def _backproject(depth: np.ndarray, flat: np.ndarray, kx: np.ndarray, ky: np.ndarray):
    """Probe points X, Y, Z (m, P) float32 of depth maps (m, h, w) and their validity."""
    z = depth.reshape(depth.shape[0], -1)[:, flat]
    ok = _valid_depth(z)
    z = np.where(ok, z, np.float32(0.0))
    return kx * z, ky * z, z, ok


def _rel_transform(r_src, t_src, r_tgt, t_tgt):
    """tgt <- src: ``R = R_tgt^T R_src``, ``t = R_tgt^T (t_src - t_tgt)`` (float64 in, float32 out).

    Written elementwise (no BLAS), so each pair's value does not depend on how
    many pairs are computed together: this keeps sIoU exactly symmetric.
    """
    R = (
        r_tgt[..., 0, :, None] * r_src[..., 0, None, :]
        + r_tgt[..., 1, :, None] * r_src[..., 1, None, :]
        + r_tgt[..., 2, :, None] * r_src[..., 2, None, :]
    )
    d = t_src - t_tgt
    t = r_tgt[..., 0, :] * d[..., 0, None] + r_tgt[..., 1, :] * d[..., 1, None] + r_tgt[..., 2, :] * d[..., 2, None]
    return R.astype(np.float32), t.astype(np.float32)


def _visible_mask(X, Y, Z, ok, R, t, K, h, w):
    """(n,) False where NO source probe can land in front of and inside the target.

    Exact culling: the valid probes lie in their axis-aligned box (source camera
    coordinates). If the box's 8 corners, moved into the target camera, are all
    outside one of the half-spaces ``z > 0``, ``u >= -0.5`` (``fx x + (cx + .5) z >= 0``),
    ``u < w - .5``, ``v >= -.5``, ``v < h - .5``, then so is every probe (a half-space
    is convex): Ax = Ac = 0. A small tolerance keeps float rounding from culling
    a pair that has a valid probe.
    """
    n = R.shape[0]
    has = ok.any(axis=1)
    inf = np.float32(np.inf)
    lo = np.stack([np.where(ok, A, inf).min(axis=1) for A in (X, Y, Z)], axis=1).astype(np.float64)
    hi = np.stack([np.where(ok, A, -inf).max(axis=1) for A in (X, Y, Z)], axis=1).astype(np.float64)
    lo = np.where(has[:, None], lo, 0.0)
    hi = np.where(has[:, None], hi, 0.0)
    sel = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # (8, 3) lo/hi choice
    corners = np.where(sel[None].astype(bool), hi[:, None, :], lo[:, None, :])  # (a, 8, 3)
    ct = np.einsum("nij,nkj->nki", R.astype(np.float64), np.broadcast_to(corners, (n, 8, 3))) + t[:, None, :]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    planes = np.array(
        [[0.0, 0.0, 1.0], [fx, 0.0, cx + 0.5], [-fx, 0.0, w - 0.5 - cx], [0.0, fy, cy + 0.5], [0.0, -fy, h - 0.5 - cy]]
    )
    dist = ct @ planes.T  # (n, 8, 5), inside is positive
    tol = 1e-4 * (1.0 + np.linalg.norm(ct, axis=2, keepdims=True)) * np.linalg.norm(planes, axis=1)
    outside_one_plane = np.all(dist + tol <= 0, axis=1).any(axis=1)
    return np.broadcast_to(has, (n,)) & ~outside_one_plane


def _directional(X, Y, Z, ok, R, t, tgt, tgt_max, K, cells, tol):
    """Project source probes into targets; returns (Ax (n,), Ac (n,)).

    X, Y, Z, ok (a, P) with a in {1, n}: source probes in source camera
    coordinates; R (n, 3, 3), t (n, 3): target <- source; tgt (b, h, w) target
    depth with b in {1, n}; tgt_max: its ``_max4_map`` or None ('nearest').
    Pairs that ``_visible_mask`` proves empty are skipped (exactly 0).
    """
    n = R.shape[0]
    keep = _visible_mask(X, Y, Z, ok, R, t, K, tgt.shape[1], tgt.shape[2])
    ax = np.zeros(n)
    ac = np.zeros(n)
    if not keep.any():
        return ax, ac
    if not keep.all():
        sub = np.nonzero(keep)[0]
        pick = (lambda a: a[sub] if a is not None and a.shape[0] > 1 else a)
        X, Y, Z, ok, tgt, tgt_max = (pick(a) for a in (X, Y, Z, ok, tgt, tgt_max))
        ax[sub], ac[sub] = _project(X, Y, Z, ok, R[sub], t[sub], tgt, tgt_max, K, cells, tol)
        return ax, ac
    return _project(X, Y, Z, ok, R, t, tgt, tgt_max, K, cells, tol)


def _project(X, Y, Z, ok, R, t, tgt, tgt_max, K, cells, tol):
    """``_directional`` without culling."""
    n = R.shape[0]
    b, h, w = tgt.shape
    x = R[:, 0, 0, None] * X + R[:, 0, 1, None] * Y + R[:, 0, 2, None] * Z + t[:, 0, None]
    y = R[:, 1, 0, None] * X + R[:, 1, 1, None] * Y + R[:, 1, 2, None] * Z + t[:, 1, None]
    z = R[:, 2, 0, None] * X + R[:, 2, 1, None] * Y + R[:, 2, 2, None] * Z + t[:, 2, None]
    front = z > np.float32(1e-6)
    zs = np.where(front, z, np.float32(1.0))
    uf = np.float32(K[0, 0]) * (x / zs) + np.float32(K[0, 2])
    vf = np.float32(K[1, 1]) * (y / zs) + np.float32(K[1, 2])
    ui = np.floor(uf + np.float32(0.5))
    vi = np.floor(vf + np.float32(0.5))
    inside = front & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & ok
    ui = np.where(inside, ui, 0).astype(np.int64)
    vi = np.where(inside, vi, 0).astype(np.int64)
    base = (np.arange(n, dtype=np.int64) * (h * w))[:, None] if b > 1 else 0
    dt = tgt.reshape(-1)[base + vi * w + ui]
    valid = inside & _valid_depth(dt)
    if tgt_max is not None:
        # The surface depth at the sub-pixel point lies within the 4 samples
        # around it (smooth surface): compare against their maximum so coarse
        # depth maps do not turn slanted surfaces into false occluders.
        fu = np.where(inside, np.clip(np.floor(uf), 0, w - 1), 0).astype(np.int64)
        fv = np.where(inside, np.clip(np.floor(vf), 0, h - 1), 0).astype(np.int64)
        dt = tgt_max.reshape(-1)[base + fv * w + fu]
    valid &= z <= dt + np.float32(tol)
    ax = valid.mean(axis=1)
    cx_n, cy_n = cells
    r_idx, p_idx = np.nonzero(valid)
    cell = (vi[r_idx, p_idx] * cy_n // h) * cx_n + (ui[r_idx, p_idx] * cx_n // w)
    hit = np.zeros((n, cx_n * cy_n), dtype=bool)
    hit[r_idx, cell] = True
    return ax, hit.mean(axis=1)


def _combine(a1, a2):
    """``a1 a2 / (a1 + a2 - a1 a2)`` = eq. 13 in screen fractions; 0 when both are 0."""
    den = a1 + a2 - a1 * a2
    return np.where(den > 0, a1 * a2 / np.where(den > 0, den, 1.0), 0.0)


def siou_batch(
    depth_a,
    pose_a,
    depths_b,
    poses_b,
    K,
    n_probes: int = 1200,
    cells: tuple[int, int] = (16, 12),
    occlusion_tol: float = 0.01,
    mode: str = "symmetric",
    occlusion_lookup: str = "max4",
    chunk: int = 256,
) -> np.ndarray:
    """sIoU of one frame a against n frames b, vectorised -> float64 (n,).

    ``depth_a`` (h, w), ``pose_a`` (7,); ``depths_b`` (n, h, w), ``poses_b`` (n, 7)
    (rows with NaN give NaN). See the module docstring for conventions and the
    exact formula. Point maths is float32; ``chunk`` bounds peak memory
    (~chunk * n_probes * 100 B).
    """
    if mode not in SIOU_MODES:
        raise ValueError(f"mode must be one of {SIOU_MODES}, got {mode!r}")
    if occlusion_lookup not in OCCLUSION_LOOKUPS:
        raise ValueError(f"occlusion_lookup must be one of {OCCLUSION_LOOKUPS}, got {occlusion_lookup!r}")
    k = intrinsics_matrix(K)
    da = np.asarray(depth_a)
    db = np.asarray(depths_b)
    if da.ndim != 2:
        raise ValueError(f"depth_a must be (h, w), got shape {da.shape}")
    if db.ndim != 3 or db.shape[1:] != da.shape:
        raise ValueError(f"depths_b must be (n, {da.shape[0]}, {da.shape[1]}), got shape {db.shape}")
    pa = as_pose(pose_a, "pose_a")
    pb = np.asarray(poses_b, dtype=np.float64)
    if pb.shape != (db.shape[0], 7):
        raise ValueError(f"poses_b must be ({db.shape[0]}, 7), got shape {pb.shape}")
    if len(cells) != 2 or min(cells) < 1:
        raise ValueError(f"cells must be (cells_x, cells_y) >= 1, got {cells}")
    cells = (int(cells[0]), int(cells[1]))
    n = pb.shape[0]
    out = np.full(n, np.nan)
    known = np.nonzero(np.isfinite(pb).all(axis=1))[0]
    if known.size == 0:
        return out
    h, w = da.shape
    vv, uu = probe_grid(h, w, n_probes)
    flat = vv * w + uu
    kx = ((uu - k[0, 2]) / k[0, 0]).astype(np.float32)
    ky = ((vv - k[1, 2]) / k[1, 1]).astype(np.float32)
    da32 = da.astype(np.float32)[None]
    db32 = db.astype(np.float32, copy=False)
    max4 = occlusion_lookup == "max4"
    Xa, Ya, Za, oka = _backproject(da32, flat, kx, ky)
    amax = _max4_map(da32) if max4 and mode == "symmetric" else None
    ra = quat_to_matrix(pa[3:])[None]
    ta = pa[None, :3]
    for start in range(0, known.size, chunk):
        sel = known[start : start + chunk]
        rb = quat_to_matrix(pb[sel, 3:])
        tb = pb[sel, :3]
        dsel = db32[sel]
        r_ba, t_ba = _rel_transform(ra, ta, rb, tb)
        bmax = _max4_map(dsel) if max4 else None
        ax_ab, ac_ab = _directional(Xa, Ya, Za, oka, r_ba, t_ba, dsel, bmax, k, cells, occlusion_tol)
        if mode == "reference":
            out[sel] = _combine(ax_ab, ac_ab)
            continue
        r_ab, t_ab = _rel_transform(rb, tb, ra, ta)
        Xb, Yb, Zb, okb = _backproject(dsel, flat, kx, ky)
        ax_ba, ac_ba = _directional(Xb, Yb, Zb, okb, r_ab, t_ab, da32, amax, k, cells, occlusion_tol)
        out[sel] = _combine(0.5 * (ax_ab + ac_ba), 0.5 * (ax_ba + ac_ab))
    return out


def siou(depth_a, pose_a, depth_b, pose_b, K, **kwargs) -> float:
    """sIoU of two frames (float in [0, 1]); kwargs as in ``siou_batch``."""
    pb = as_pose(pose_b, "pose_b")
    db = np.asarray(depth_b)
    if db.ndim != 2:
        raise ValueError(f"depth_b must be (h, w), got shape {db.shape}")
    return float(siou_batch(depth_a, pose_a, db[None], pb[None], K, **kwargs)[0])
