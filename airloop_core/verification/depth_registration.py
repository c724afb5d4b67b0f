"""Relative pose from depth geometry alone: point-to-plane ICP between two keyframes' depth samples.

Appearance (texture, light, snow, fog) changes with the condition; the 3-D shape of a place does
not. Each keyframe keeps a bounded sample of its depth image (``depth_samples``): per point the
pixel (u, v), the depth z and the depth's pixel gradient (dz/du, dz/dv). Like the keypoints, this
needs no intrinsics; ``camera_cloud(samples, K)`` makes camera-frame points and unit normals of it
(the normal is the cross product of the back-projection's derivatives along u and v, which the
gradient gives: d/du [z r] = z_u r + z r_u, with r = ((u - cx)/fx, (v - cy)/fy, 1) and
r_u = (1/fx, 0, 0) for a pinhole).

With lens distortion (``distortion``, :mod:`.distortion`) the samples stay raw pixels, where the
depth image is registered to the raw colour image: their rays are those of the undistorted pixels
(r_u and r_v by central differences), and a point is looked up in the other image at its distorted
projection.

``register(source, target, K, image_size)`` estimates the pose of the source camera in the target
camera's frame, ``T_t_s``, by point-to-plane ICP (Chen & Medioni):

    minimise  sum_i  ( n_i . (T_t_s p_i - q_i) )^2

over the nearest target point q_i (normal n_i, normals within ``normal_deg``) of each transformed
source point p_i. It starts from a few rotations about the camera's vertical axis (a loop can be
seen from another heading), each run on a balanced prefix of the source with coarse gates; the
best is refined on all points with fine gates (the ICP machinery: :mod:`.icp`).

Accepting is strict because a wrong place can also be made of planes:

- degeneracy: the point-to-plane information matrix over the inliers, its rotation columns scaled
  by the inliers' RMS range (both blocks in metres), divided by the number of inliers; its smallest
  eigenvalue says which fraction of the points constrains the weakest direction. A ground plane
  alone constrains 3 of 6 DoF and a ground with one wall 5 (a slide along the wall): both 0;
- overlap: of the points one camera should see of the other's (they project into its image within
  ``max_depth_m``), a fraction >= ``min_overlap`` must lie within ``inlier_m`` of a surface there,
  both ways; and the same fraction averaged over surface orientations (normal cells) must reach
  ``min_balanced_overlap``: on level cameras the ground fits at any place, so it counts once;
- free space: of those points, at most ``max_free_space_violation`` may lie where the other camera
  saw through them (in front of its surface there, or where it saw nothing within range, as in the
  sky). A wrong place made of the same kind of planes fits many points, but its other walls stand
  where this place is open; occlusion (a point behind the other's surface) is no violation;
- covariance: Gauss-Newton of the plane distances for a right perturbation (``covariance``).

Samples are spread over the depth gradient's direction and steepness (normal-space sampling,
Rusinkiewicz & Levoy 2001), in turn, so a prefix is a balanced subsample and the ground, most of
a view but a constraint on height, roll and pitch only, does not take the point budget from the
walls that fix the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .covariance import gauss_newton_covariance, perturb_right
from .distortion import NO_DISTORTION, Distortion, undistort_pixels
from .icp import ProjectiveAssociation, associate, icp, point_to_plane_step, project_points

__all__ = ["SAMPLE_COLUMNS", "RegistrationConfig", "Registration", "depth_samples", "check_samples",
           "camera_cloud", "register", "REGISTRATION_REASONS"]

SAMPLE_COLUMNS = 5  # u, v (pixels of the original image), z (metres), dz/du, dz/dv (metres per pixel)
_NORMAL_BINS = 6  # azimuth x elevation cells of the camera-frame normal (balanced overlap)

REGISTRATION_REASONS = (
    "ok",
    "too_few_points",        # a cloud has fewer than min_inliers points
    "too_few_inliers",       # ICP ended with fewer than min_inliers points on the other's surfaces
    "degenerate_geometry",   # the inliers leave a direction (nearly) unconstrained
    "low_overlap",           # what each camera should see of the other's points is not there
    "free_space_violation",  # one camera sees through where the other has surfaces
)


def check_samples(samples, name: str = "depth samples") -> np.ndarray:
    """The samples as float64 (M, 5) (ValueError naming what is wrong)."""
    s = np.asarray(samples)
    if s.ndim != 2 or s.shape[1] != SAMPLE_COLUMNS:
        raise ValueError(f"{name} must be (M, {SAMPLE_COLUMNS}) [u v z dz/du dz/dv], got shape {s.shape}")
    if not np.issubdtype(s.dtype, np.floating):
        raise ValueError(f"{name} must be floating point, got {s.dtype}")
    s = s.astype(np.float64)
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{name} contain NaN/inf")
    if np.any(s[:, 2] <= 0):
        raise ValueError(f"{name} hold a depth <= 0")
    return s


def depth_samples(depth, max_points: int = 1024, max_depth_m: float = 20.0, edge_ratio: float = 0.05,
                  crease_ratio: float = 0.01, seed: int = 0) -> np.ndarray:
    """float32 (M <= max_points, 5) samples [u, v, z, dz/du, dz/dv] of a float depth image (metres).

    A pixel is left out when its depth is unknown (NaN, <= 0), beyond ``max_depth_m`` (sky planes,
    the far ground whose normals are noise), on an occlusion edge (a 4-neighbour differs by more
    than ``edge_ratio`` of its depth) or on a crease where two surfaces meet (the normal would be
    a blend of theirs): on a plane the inverse depth is affine in (u, v), so its second difference
    along u or v must stay within ``crease_ratio`` of it. The order is round robin over cells of the gradient's
    direction and relative steepness, random (``seed``) within a cell.
    """
    z = np.asarray(depth)
    if z.ndim != 2 or z.shape[0] < 8 or z.shape[1] < 8:
        raise ValueError(f"depth must be a 2-D image of at least 8x8, got shape {z.shape}")
    if not np.issubdtype(z.dtype, np.floating):
        raise ValueError(f"depth must be float metres (depth_metres converts millimetres), got {z.dtype}")
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or max_points < 16:
        raise ValueError(f"max_points must be an integer >= 16, got {max_points!r}")
    if not (np.isfinite(max_depth_m) and max_depth_m > 0):
        raise ValueError(f"max_depth_m must be > 0, got {max_depth_m!r}")
    z = z.astype(np.float64)
    with np.errstate(invalid="ignore"):
        zz = np.where(np.isfinite(z) & (z > 0) & (z <= max_depth_m), z, np.nan)
        c = zz[1:-1, 1:-1]
        right, left, down, up = zz[1:-1, 2:], zz[1:-1, :-2], zz[2:, 1:-1], zz[:-2, 1:-1]
        nb = np.stack([right, left, down, up], -1)
        good = np.isfinite(c) & np.all(np.abs(nb - c[..., None]) <= edge_ratio * c[..., None], -1)
        w = 1.0 / c
        bend = np.maximum(np.abs(1 / right + 1 / left - 2 * w), np.abs(1 / down + 1 / up - 2 * w))
        good &= bend <= crease_ratio * w
    vv, uu = np.nonzero(good)
    if len(vv) == 0:
        return np.zeros((0, SAMPLE_COLUMNS), np.float32)
    zc = c[vv, uu]
    zu = 0.5 * (right[vv, uu] - left[vv, uu])
    zv = 0.5 * (down[vv, uu] - up[vv, uu])
    # cells: 8 gradient directions x 3 relative steepness levels (flat facing the camera, slanted, grazing)
    ang = np.floor((np.arctan2(zv, zu) + np.pi) / (2 * np.pi) * 8).astype(np.int64) % 8
    steep = np.hypot(zu, zv) / zc
    cell = np.where(steep < 0.005, 0, 1 + ang * 2 + (steep >= 0.05))
    order = np.random.default_rng(seed).permutation(len(zc))
    cell = cell[order]
    srt = np.argsort(cell, kind="stable")
    counts = np.bincount(cell)
    rank = np.empty(len(cell), np.int64)
    rank[srt] = np.arange(len(cell)) - (np.cumsum(counts) - counts)[cell[srt]]
    take = order[np.argsort(rank, kind="stable")[:max_points]]
    out = np.stack([uu[take] + 1.0, vv[take] + 1.0, zc[take], zu[take], zv[take]], 1)
    return out.astype(np.float32)


def _rays(u, v, k, distortion: Distortion) -> np.ndarray:
    """(M, 3) rays (z = 1) of raw pixels."""
    x = undistort_pixels(np.stack([u, v], 1), k, distortion)
    return np.stack([(x[:, 0] - k[0, 2]) / k[0, 0], (x[:, 1] - k[1, 2]) / k[1, 1], np.ones_like(u)], 1)


def camera_cloud(samples, K, distortion: Distortion = NO_DISTORTION) -> np.ndarray:
    """float64 (M, 6): camera-frame points (metres) and unit normals facing the camera.

    A sample whose pixel has no ray (beyond the distortion model's reach) is NaN.
    """
    s = check_samples(samples)
    k = np.asarray(K, np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"K must be a finite 3x3 pinhole matrix, got {K!r}")
    u, v, z, zu, zv = s.T
    r = _rays(u, v, k, distortion)
    if distortion.identity:
        pu = zu[:, None] * r + np.stack([z / k[0, 0], 0 * z, 0 * z], 1)
        pv = zv[:, None] * r + np.stack([0 * z, z / k[1, 1], 0 * z], 1)
    else:
        ru = _rays(u + 0.5, v, k, distortion) - _rays(u - 0.5, v, k, distortion)
        rv = _rays(u, v + 0.5, k, distortion) - _rays(u, v - 0.5, k, distortion)
        pu = zu[:, None] * r + z[:, None] * ru
        pv = zv[:, None] * r + z[:, None] * rv
    n = np.cross(pu, pv)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    p = r * z[:, None]
    n[np.sum(n * p, 1) > 0] *= -1
    return np.concatenate([p, n], 1)


@dataclass(frozen=True)
class RegistrationConfig:
    """Thresholds of ``register`` (metres, degrees).

    yaw_hypotheses_deg: initial rotations about the camera's vertical axis.
    up_axis: the vertical in camera coordinates (optical frame: -y is up).
    coarse_gates_m / fine_gates_m: correspondence gates, one ICP stage each, tried with the first
      ``coarse_points`` source points per hypothesis / with all of them for the best one.
    iterations: most Gauss-Newton steps per stage (a stage ends once the step is below 1e-4).
    inlier_m: plane distance of an inlier; normal_deg: largest angle between matched normals.
    min_inliers: fewest inliers (and points per cloud).
    min_constraint: smallest eigenvalue of the scaled per-inlier information matrix (module doc).
    min_overlap, min_balanced_overlap: see the module doc; the balanced one averages over normal
      cells holding >= min_cell_points of the points expected in view.
    max_depth_m: points farther than this are not expected in the other's view.
    min_sigma_m: floor of the residual standard deviation in the covariance.
    free_space_m, free_space_ratio: a point lies in front of the other's surface when it is nearer
      by more than max(free_space_m, free_space_ratio * depth); max_free_space_violation: the
      largest fraction of the expected points that may (module doc).
    """

    yaw_hypotheses_deg: tuple = (0.0, -15.0, 15.0, -30.0, 30.0)
    up_axis: tuple = (0.0, -1.0, 0.0)
    coarse_gates_m: tuple = (1.5, 0.8)
    fine_gates_m: tuple = (0.5, 0.3)
    iterations: int = 8
    coarse_points: int = 256
    inlier_m: float = 0.05
    normal_deg: float = 30.0
    min_inliers: int = 100
    min_constraint: float = 0.001
    min_overlap: float = 0.65
    min_balanced_overlap: float = 0.55
    min_cell_points: int = 20
    max_depth_m: float = 20.0
    min_sigma_m: float = 0.005
    free_space_m: float = 0.1
    free_space_ratio: float = 0.05
    max_free_space_violation: float = 0.08

    def __post_init__(self):
        if not self.yaw_hypotheses_deg or not np.all(np.isfinite(self.yaw_hypotheses_deg)):
            raise ValueError(f"yaw_hypotheses_deg must be finite and not empty, got {self.yaw_hypotheses_deg!r}")
        a = np.asarray(self.up_axis, np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
            raise ValueError(f"up_axis must be a non-zero 3-vector, got {self.up_axis!r}")
        for name in ("coarse_gates_m", "fine_gates_m"):
            g = getattr(self, name)
            if not g or not all(np.isfinite(x) and x > 0 for x in g):
                raise ValueError(f"{name} must be positive metres, not empty, got {g!r}")
        for name in ("iterations", "coarse_points", "min_inliers", "min_cell_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("inlier_m", "max_depth_m", "min_sigma_m", "min_constraint", "free_space_m", "free_space_ratio"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if not 0 < self.normal_deg < 90:
            raise ValueError(f"normal_deg must be in (0, 90), got {self.normal_deg!r}")
        for name in ("min_overlap", "min_balanced_overlap", "max_free_space_violation"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")


@dataclass
class Registration:
    """Result of ``register``.

    T_t_s: 4x4 pose of the source camera in the target camera's frame (the last estimate also when
    rejected); covariance: 6x6 (x y z rot_x rot_y rot_z) of a right perturbation of T_t_s, None
    without a fit; inliers; overlap and balanced_overlap (each the smaller of the two directions);
    rmse_m (plane distance over the inliers); constraint (smallest scaled eigenvalue); cond (condition
    number of the Hessian); free_space_violation (the larger of the two directions); reason: one of
    ``REGISTRATION_REASONS``.
    """

    T_t_s: np.ndarray
    covariance: np.ndarray | None
    reason: str
    inliers: int = 0
    overlap: float = 0.0
    balanced_overlap: float = 0.0
    rmse_m: float = float("nan")
    constraint: float = 0.0
    cond: float = float("inf")
    free_space_violation: float = 1.0

    @property
    def accepted(self) -> bool:
        return self.reason == "ok"


def _normal_cells(n: np.ndarray) -> np.ndarray:
    az = np.arctan2(n[:, 0], n[:, 2])
    el = np.arcsin(np.clip(n[:, 1], -1, 1))
    b = _NORMAL_BINS
    return (np.clip(((az + np.pi) / (2 * np.pi) * b).astype(np.int64), 0, b - 1) * b
            + np.clip(((el + np.pi / 2) / np.pi * b).astype(np.int64), 0, b - 1))


def _overlap(T_t_s, src, tgt, tree, K, image_size, c: RegistrationConfig, cos_normal):
    """(overlap, balanced overlap, free-space violations) of the source points expected in the
    target's view (module doc). A violation is a point the target camera should have seen but saw
    through: it lies in front of the target's surface there, or where the target saw nothing within
    range (no sample near the pixel, as in the sky)."""
    p = src[:, :3] @ T_t_s[:3, :3].T + T_t_s[:3, 3]
    h, w = image_size
    u, v, front = project_points(p, K, tree.distortion)
    vis = np.nonzero(front & (p[:, 2] <= c.max_depth_m) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1))[0]
    if len(vis) < c.min_inliers:
        return 0.0, 0.0, 1.0
    i, _, r = associate(T_t_s, src[vis], tgt, tree, c.fine_gates_m[-1], cos_normal)
    ok = np.zeros(len(vis), bool)
    ok[i[np.abs(r) < c.inlier_m]] = True
    j, _, g = tree.lookup(p[vis])
    zt = tgt[j, 2]
    near = g <= tree.spacing
    front = near & (p[vis, 2] < zt - np.maximum(c.free_space_m, c.free_space_ratio * zt))
    hole = (g > 3 * tree.spacing) & (p[vis, 2] < 0.8 * c.max_depth_m)
    violation = float(np.mean(~ok & (front | hole)))
    cells = _normal_cells(src[vis, 3:] @ T_t_s[:3, :3].T)
    n = np.bincount(cells, minlength=_NORMAL_BINS ** 2)
    k = np.bincount(cells, weights=ok, minlength=_NORMAL_BINS ** 2)
    big = n >= c.min_cell_points
    return float(ok.mean()), float(np.mean(k[big] / n[big])) if big.any() else 0.0, violation


def register(source, target, K, image_size, config: RegistrationConfig | None = None,
             distortion: Distortion | None = None) -> Registration:
    """Pose of the source camera in the target camera's frame from their depth samples (module doc).

    source, target: ``depth_samples`` arrays of images of ``image_size`` (height, width) seen
    through the same K and ``distortion`` (None: none). ValueError for malformed input; a failed or
    doubtful fit is a rejection.
    """
    c = config if config is not None else RegistrationConfig()
    dist = NO_DISTORTION if distortion is None else distortion
    K = np.asarray(K, np.float64)
    src_s, tgt_s = check_samples(source, "source samples"), check_samples(target, "target samples")
    src, tgt = camera_cloud(src_s, K, dist), camera_cloud(tgt_s, K, dist)
    if not dist.identity:  # samples without a ray (outside the model's reach) take no part
        keep_s, keep_t = np.isfinite(src).all(1), np.isfinite(tgt).all(1)
        src_s, src, tgt_s, tgt = src_s[keep_s], src[keep_s], tgt_s[keep_t], tgt[keep_t]
    try:
        h, w = (int(x) for x in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (height, width), got {image_size!r}") from None
    if h < 8 or w < 8:
        raise ValueError(f"image_size must be at least 8x8, got {image_size!r}")
    if len(src) < c.min_inliers or len(tgt) < c.min_inliers:
        return Registration(np.eye(4), None, "too_few_points")
    cos_normal = np.cos(np.radians(c.normal_deg))
    tree = ProjectiveAssociation(tgt_s, tgt, K, (h, w), dist)
    sub = src[:c.coarse_points]
    best = None
    for yaw in c.yaw_hypotheses_deg:
        T = np.eye(4)
        axis = np.asarray(c.up_axis, np.float64)
        T[:3, :3] = cv2.Rodrigues((axis / np.linalg.norm(axis) * np.radians(yaw)).reshape(3, 1))[0]
        T = icp(T, sub, tgt, tree, c.coarse_gates_m, c.iterations, cos_normal)
        _, _, r = associate(T, sub, tgt, tree, c.fine_gates_m[0], cos_normal)
        score = int(np.sum(np.abs(r) < c.inlier_m))
        if best is None or score > best[0]:
            best = (score, T)
    T = icp(best[1], src, tgt, tree, c.fine_gates_m, c.iterations, cos_normal)
    i, j, r = associate(T, src, tgt, tree, c.fine_gates_m[-1], cos_normal)
    keep = np.abs(r) < c.inlier_m
    i, j = i[keep], j[keep]
    if len(i) < c.min_inliers:
        return Registration(T, None, "too_few_inliers", inliers=len(i))
    for _ in range(3):  # polish on the inlier set
        T, _ = point_to_plane_step(T, src[i, :3], tgt[j, :3], tgt[j, 3:])
    p_s, q_t, n_t = src[i, :3], tgt[j, :3], tgt[j, 3:]

    def residuals(delta):
        Tp = perturb_right(T, delta)
        return np.sum((p_s @ Tp[:3, :3].T + Tp[:3, 3] - q_t) * n_t, 1)

    rmse = float(np.sqrt(np.mean(residuals(np.zeros(6)) ** 2)))
    cov, _, H, cond = gauss_newton_covariance(residuals, 6, c.min_sigma_m)
    L = float(np.sqrt(np.mean(np.sum(p_s ** 2, 1))))
    S = np.diag([1.0, 1.0, 1.0, 1 / L, 1 / L, 1 / L])
    constraint = float(max(np.linalg.eigvalsh(S @ H @ S / len(i))[0], 0.0))
    o1 = _overlap(T, src, tgt, tree, K, (h, w), c, cos_normal)
    o2 = _overlap(np.linalg.inv(T), tgt, src, ProjectiveAssociation(src_s, src, K, (h, w), dist), K, (h, w), c,
                  cos_normal)
    overlap, balanced, violation = min(o1[0], o2[0]), min(o1[1], o2[1]), max(o1[2], o2[2])
    if cov is None or not np.isfinite(cond) or constraint < c.min_constraint:
        reason = "degenerate_geometry"
    elif overlap < c.min_overlap or balanced < c.min_balanced_overlap:
        reason = "low_overlap"
    elif violation > c.max_free_space_violation:
        reason = "free_space_violation"
    else:
        reason = "ok"
    return Registration(T, cov, reason, len(i), overlap, balanced, rmse, constraint, cond, violation)
