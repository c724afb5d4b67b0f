"""Geometric verification of a loop candidate: accept or reject, with a pose and covariance.

``Verifier(config).verify(query, match, K)`` matches the two keyframes' local
features, then estimates the query's pose in the match's frame:

- RGB-D (depth at the match's keypoints): PnP on the match's 3-D points against
  the query's pixels (or, when only the query has depth, the reverse, inverted):
  a metric pose;
- monocular (no usable depth; fallback reason ``no_depth``): essential matrix:
  rotation and the direction of translation, with a translation variance that
  says the scale is unknown;
- depth geometry (``depth_registration``: point-to-plane ICP of the two keyframes'
  depth samples), when the feature path found no evidence either way (one of
  ``DEPTH_FALLBACK_REASONS``: too few features, matches or inliers, or a fit too
  loose to use; under another season, light or weather the features do not match
  while the shape of the place is the same) and both keyframes carry depth and
  depth samples of one image size. A
  feature-path rejection that is evidence AGAINST the place (inconsistent colours
  or depths, bunched inliers, a degenerate fit) is final.

The pose and covariance returned are in BODY frames (``config.body_T_camera``),
covariance order (x y z rot_x rot_y rot_z) of a right perturbation (see
``covariance``). Every rejection carries one of ``REASONS``.

With lens distortion (``distortion``, :mod:`.distortion`, from CameraInfo.d) the keypoints are
undistorted to ideal pixels of the same K for the geometry (PnP, essential matrix,
back-projection); the depth, colour and coverage of a keypoint stay those of its raw pixel,
where the depth image is registered to the raw colour image. No distortion costs nothing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..geometry import matrix_to_pose
from .covariance import transform_covariance
from .depth_registration import RegistrationConfig, register
from .distortion import NO_DISTORTION, Distortion, check_distortion_in_image, undistort_pixels
from .features import LocalFeatures
from .frames import OPTICAL_BODY_T_CAMERA, camera_to_body, check_body_T_camera
from .matching import match_features
from .monocular import solve_essential
from .rgbd import backproject, solve_pnp

__all__ = ["VerifierConfig", "VerificationResult", "Verifier", "REASONS", "FALLBACKS", "DEPTH_FALLBACK_REASONS",
           "check_intrinsics"]

REASONS = (
    "ok",
    "bad_intrinsics",          # K not a pinhole matrix of this image (zero/negative focal, NaN, wrong shape), or a
                               # distortion that turns back inside it
    "too_few_features",        # a keyframe has fewer than min_features keypoints
    "too_few_matches",         # fewer than min_matches descriptor matches pass ratio + mutual tests
    "no_depth",                # no usable depth and monocular fallback disabled
    "pnp_failed",              # USAC PnP found no model
    "essential_failed",        # USAC essential matrix / recoverPose found no model
    "too_few_inliers",
    "low_inlier_ratio",
    "high_reprojection_error",
    "degenerate_geometry",     # the pose is unobservable from the inliers (ill-conditioned Hessian)
    "low_coverage",            # inliers bunched in few cells (one textured patch can match another place)
    "depth_inconsistent",      # predicted depths disagree with the other keyframe's depth
    "colour_inconsistent",     # inliers' colours (white-balanced) disagree: a look-alike painted otherwise
    "uncertain_pose",          # the covariance says the pose is too loose (max_translation_std_m / max_rotation_std_deg)
    "too_few_points",          # depth mode: a keyframe's depth sample is smaller than the registration's min_inliers
    "low_overlap",             # depth mode: what each camera should see of the other's surfaces is not there
    "free_space_violation",    # depth mode: one camera sees through where the other has surfaces
)

# Feature-path rejections that say "no evidence" (not "evidence against"): the depth registration is tried then.
DEPTH_FALLBACK_REASONS = ("too_few_features", "too_few_matches", "pnp_failed", "too_few_inliers", "uncertain_pose")

# Why the monocular path was taken instead of RGB-D.
FALLBACKS = (
    "no_depth",                # neither keyframe has a depth image
    "few_depth_matches",       # depth exists, but too few matched keypoints have a usable value
)


def _default_body_T_camera():
    return OPTICAL_BODY_T_CAMERA.copy()


@dataclass(frozen=True)
class VerifierConfig:
    """Named thresholds of the accept/reject rules (pixels are of the original image)."""

    ratio: float | None = 0.8            # Lowe ratio test (None: off)
    mutual: bool = True                  # keep only mutual best matches
    min_features: int = 30
    min_matches: int = 20
    min_depth_points: int = 12           # matches with depth needed for the RGB-D path
    max_depth_m: float = 100.0           # farther depth (sky planes) is not used as 3-D
    pnp_threshold_px: float = 2.0        # USAC PnP inlier threshold
    essential_threshold_px: float = 1.0  # USAC essential-matrix inlier threshold
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 1000
    min_inliers: int = 20
    min_inlier_ratio: float = 0.55       # inliers / correspondences tried
    max_reprojection_error_px: float = 1.2   # RMS over inliers
    allow_mono: bool = True
    mono_min_inliers: int = 30
    mono_min_inlier_ratio: float = 0.5
    mono_max_error_px: float = 1.0       # RMS over inliers: Sampson, or reprojection of the rotation-only fit
    rotation_only_px: float = 1.5        # monocular: a pure rotation this close (median) means no parallax
    mono_translation_variance: float = 1e4   # m^2 per axis: scale unknown
    min_sigma_px: float = 0.3            # floor of the residual standard deviation
    # variance inflation for what the pixel-noise model omits (noise of the 3-D points, of the match's
    # keypoints); calibrated with bench/bench_verification.py so the errors' NEES fits chi-square
    covariance_scale: float = 3.0
    mono_covariance_scale: float = 5.0   # the same for the monocular rotation
    max_translation_std_m: float = 0.15  # RGB-D: largest translation standard deviation accepted
    max_rotation_std_deg: float = 3.0    # RGB-D: largest rotation standard deviation accepted
    mono_max_rotation_std_deg: float = 5.0
    coverage_grid: int = 4               # cells per side of the inlier-coverage grid
    min_inlier_coverage: float = 0.2     # fraction of grid cells (both images) that must hold an inlier
    depth_consistency_tol: float = 0.1   # relative depth disagreement tolerated per inlier
    min_depth_consistency: float = 0.5   # fraction of comparable inliers that must agree
    colour_tol: float = 0.2              # largest white-balanced log-chromaticity difference per inlier
    min_colour_consistency: float = 0.5  # fraction of inliers whose colours must agree (NaN: no colour, passes)
    max_condition: float = 1e12          # Hessian condition number above which geometry is degenerate
    depth_fallback: bool = True          # try the depth registration after DEPTH_FALLBACK_REASONS
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    # the same for the depth registration; none: its residual floor (registration.min_sigma_m) already
    # makes it conservative on the synthetic world's exact depth (bench/bench_cross_condition.py's NEES)
    depth_covariance_scale: float = 1.0
    body_T_camera: np.ndarray = field(default_factory=_default_body_T_camera)

    def __post_init__(self):
        object.__setattr__(self, "body_T_camera", check_body_T_camera(self.body_T_camera))
        if self.ratio is not None and not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1] or None, got {self.ratio!r}")
        for name in ("min_features", "min_matches", "min_depth_points", "min_inliers", "mono_min_inliers",
                     "ransac_max_iters"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("max_depth_m", "pnp_threshold_px", "essential_threshold_px", "max_reprojection_error_px",
                     "mono_max_error_px", "mono_translation_variance", "min_sigma_px", "max_condition",
                     "covariance_scale", "mono_covariance_scale", "max_translation_std_m", "max_rotation_std_deg",
                     "mono_max_rotation_std_deg", "depth_consistency_tol",
                     "rotation_only_px",
                     "colour_tol", "depth_covariance_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if isinstance(self.coverage_grid, bool) or not isinstance(self.coverage_grid, (int, np.integer)) \
                or not 1 <= self.coverage_grid <= 32:
            raise ValueError(f"coverage_grid must be an integer in 1..32, got {self.coverage_grid!r}")
        for name in ("min_inlier_ratio", "mono_min_inlier_ratio", "min_inlier_coverage", "min_depth_consistency",
                     "min_colour_consistency"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if not isinstance(self.registration, RegistrationConfig):
            raise ValueError(f"registration must be a RegistrationConfig, got {type(self.registration).__name__}")
        if not 0 < self.ransac_confidence < 1:
            raise ValueError(f"ransac_confidence must be in (0, 1), got {self.ransac_confidence!r}")


@dataclass
class VerificationResult:
    """Outcome of one verification.

    T_match_query: 4x4 pose of the query BODY in the match body's frame (None when
    no estimate was made); covariance: 6x6 SPD (x y z rot_x rot_y rot_z) or None.
    mode: 'rgbd' | 'mono' | 'depth' | None (rejected before estimation). fallback: why
    the monocular path was taken (one of ``FALLBACKS``), or for 'depth' the feature
    path's rejection (one of ``DEPTH_FALLBACK_REASONS``), else None. For 'mono' the
    translation is a unit direction, or zero when the views had no parallax, and its
    variance is ``mono_translation_variance``. For 'depth': inliers are registered
    points, inlier_ratio and overlap the overlap (fraction of the points expected in
    the other's view found on its surfaces), rmse_m their plane distance (RMS).
    """

    accepted: bool
    reason: str
    T_match_query: np.ndarray | None = None
    covariance: np.ndarray | None = None
    inliers: int = 0
    inlier_ratio: float = 0.0
    reprojection_rmse_px: float = float("nan")
    mode: str | None = None
    time_s: float = 0.0
    matches: int = 0
    fallback: str | None = None
    coverage: float = 0.0
    depth_consistency: float = float("nan")
    colour_consistency: float = float("nan")
    overlap: float = float("nan")
    rmse_m: float = float("nan")

    @property
    def pose7(self) -> np.ndarray | None:
        """``[x, y, z, qx, qy, qz, qw]`` of T_match_query (None without an estimate)."""
        return None if self.T_match_query is None else matrix_to_pose(self.T_match_query)


def check_intrinsics(K, image_size) -> str | None:
    """None when K is a usable pinhole matrix for an image of ``image_size``, else why not."""
    try:
        k = np.asarray(K, np.float64)
    except (TypeError, ValueError):
        return f"K is not numeric: {K!r}"
    if k.shape != (3, 3):
        return f"K must be 3x3, got shape {k.shape}"
    if not np.all(np.isfinite(k)):
        return "K contains NaN/inf"
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        return f"K focal lengths must be > 0, got fx={k[0, 0]}, fy={k[1, 1]}"
    if not np.allclose(k[2], [0, 0, 1]):
        return f"K last row must be [0, 0, 1], got {k[2].tolist()}"
    h, w = image_size
    if not (-0.5 <= k[0, 2] <= w - 0.5 and -0.5 <= k[1, 2] <= h - 0.5):
        return f"K principal point ({k[0, 2]}, {k[1, 2]}) lies outside the {w}x{h} image (K of another resolution?)"
    return None


def grid_coverage(pts: np.ndarray, image_size, grid: int) -> float:
    """Fraction of a grid x grid partition of the image holding at least one of pts (N, 2)."""
    if len(pts) == 0:
        return 0.0
    h, w = image_size
    cu = np.clip((pts[:, 0] + 0.5) * grid // w, 0, grid - 1).astype(np.int64)
    cv = np.clip((pts[:, 1] + 0.5) * grid // h, 0, grid - 1).astype(np.int64)
    return len(np.unique(cv * grid + cu)) / float(grid * grid)


def colour_consistency(a: LocalFeatures, ia: np.ndarray, b: LocalFeatures, ib: np.ndarray, tol: float) -> float:
    """Fraction of pairs (ia, ib) whose chromaticities agree within ``tol`` (NaN: a record has no colour).

    Chromaticity = log colour relative to the image's white (removes a global
    tint or exposure change) minus its mean over channels (removes brightness).
    """
    if a.colours is None or b.colours is None or len(ia) == 0:
        return float("nan")

    def chroma(rec, idx):
        lc = np.log(rec.colours[idx].astype(np.float64) + 8.0) - np.log(rec.white.astype(np.float64) + 8.0)
        return lc - lc.mean(1, keepdims=True)

    return float(np.mean(np.abs(chroma(a, ia) - chroma(b, ib)).max(1) <= tol))


class Verifier:
    """Stateless apart from its config; safe to call from one worker thread at a time per instance."""

    def __init__(self, config: VerifierConfig | None = None):
        self.config = config if config is not None else VerifierConfig()

    def verify(self, query: LocalFeatures, match: LocalFeatures, K, depth_fallback: bool = True,
               distortion: Distortion | None = None) -> VerificationResult:
        """``depth_fallback`` False skips the depth registration this once (a caller shedding load);
        ``distortion``: the camera's lens distortion (:func:`.distortion.check_distortion`; None: none),
        one for both keyframes as K is."""
        t0 = time.perf_counter()
        dist = NO_DISTORTION if distortion is None else distortion
        if not isinstance(dist, Distortion):
            raise TypeError(f"distortion must be a Distortion (check_distortion), got {type(distortion).__name__}")
        res = self._verify(query, match, K, depth_fallback, dist)
        res.time_s = time.perf_counter() - t0
        return res

    def depth_applies(self, res: VerificationResult, query: LocalFeatures, match: LocalFeatures) -> bool:
        """Whether the depth registration follows the feature path's ``res`` for this pair."""
        return (not res.accepted and res.reason in DEPTH_FALLBACK_REASONS and self.config.depth_fallback
                and query.cloud is not None and match.cloud is not None
                and query.has_depth and match.has_depth  # a record stripped of its depth is monocular
                and tuple(query.image_size) == tuple(match.image_size))

    def _verify(self, query, match, K, depth_fallback: bool, distortion: Distortion) -> VerificationResult:
        res = self._features(query, match, K, distortion)
        if depth_fallback and self.depth_applies(res, query, match):
            return self._depth(query, match, np.asarray(K, np.float64), res, distortion)
        return res

    def _depth(self, query: LocalFeatures, match: LocalFeatures, K, feature_res,
               distortion: Distortion) -> VerificationResult:
        """Depth registration of the query's samples onto the match's (T_match_query, camera frames)."""
        c = self.config
        reg = register(query.cloud, match.cloud, K, match.image_size, c.registration, distortion)
        common = dict(inliers=reg.inliers, inlier_ratio=float(reg.overlap), mode="depth", matches=feature_res.matches,
                      fallback=feature_res.reason, overlap=float(reg.overlap), rmse_m=float(reg.rmse_m))
        if reg.covariance is None:
            return VerificationResult(False, reg.reason, **common)
        T_body, cov_body = camera_to_body(reg.T_t_s, reg.covariance * c.depth_covariance_scale, c.body_T_camera)
        reason = reg.reason
        sd = np.sqrt(np.diag(cov_body))
        if reason == "ok" and not reg.cond <= c.max_condition:
            reason = "degenerate_geometry"
        elif reason == "ok" and (np.degrees(sd[3:].max()) > c.max_rotation_std_deg or sd[:3].max() > c.max_translation_std_m):
            reason = "uncertain_pose"
        return VerificationResult(reason == "ok", reason, T_body, cov_body, **common)

    def _features(self, query, match, K, distortion: Distortion) -> VerificationResult:
        c = self.config
        if not isinstance(query, LocalFeatures) or not isinstance(match, LocalFeatures):
            raise TypeError(f"verify needs LocalFeatures, got {type(query).__name__} and {type(match).__name__}")
        if query.kind != match.kind:
            raise ValueError(f"query features are {query.kind}, match features are {match.kind}")
        for rec in (query, match):
            if check_intrinsics(K, rec.image_size) is not None or (
                    not distortion.identity and check_distortion_in_image(distortion, K, rec.image_size) is not None):
                return VerificationResult(False, "bad_intrinsics")
        K = np.asarray(K, np.float64)
        if len(query) < c.min_features or len(match) < c.min_features:
            return VerificationResult(False, "too_few_features")
        iq, im = match_features(query, match, c.ratio, c.mutual)
        n = len(iq)
        if n < c.min_matches:
            return VerificationResult(False, "too_few_matches", matches=n)
        # ideal pixels for the geometry (the raw ones themselves without distortion)
        xq = undistort_pixels(query.keypoints, K, distortion)
        xm = undistort_pixels(match.keypoints, K, distortion)
        zm = self._usable_depth(match, im)
        zq = self._usable_depth(query, iq)
        if zm.sum() >= c.min_depth_points:
            return self._rgbd(match, im[zm], xm, query, iq[zm], xq, K, n, invert=False)
        if zq.sum() >= c.min_depth_points:
            return self._rgbd(query, iq[zq], xq, match, im[zq], xm, K, n, invert=True)
        fallback = "few_depth_matches" if (query.has_depth or match.has_depth) else "no_depth"
        if not c.allow_mono:
            return VerificationResult(False, "no_depth", matches=n, fallback=fallback)
        return self._mono(match, im, xm, query, iq, xq, K, n, fallback)

    def _usable_depth(self, rec: LocalFeatures, idx: np.ndarray) -> np.ndarray:
        if rec.depth is None:
            return np.zeros(len(idx), bool)
        z = rec.depth[idx]
        with np.errstate(invalid="ignore"):
            return np.isfinite(z) & (z > 0) & (z <= self.config.max_depth_m)

    def _rgbd(self, src: LocalFeatures, idx_src, x_src, dst: LocalFeatures, idx_dst, x_dst, K, n_matches,
              invert: bool) -> VerificationResult:
        """PnP of src's 3-D points against dst's pixels (src = match unless ``invert``); ``x_src``, ``x_dst``:
        the records' keypoints as ideal pixels."""
        c = self.config
        X = backproject(x_src[idx_src], src.depth[idx_src], K)
        est = solve_pnp(X, x_dst[idx_dst], K, c.pnp_threshold_px, c.ransac_confidence, c.ransac_max_iters,
                        c.min_sigma_px)
        if est is None:
            return VerificationResult(False, "pnp_failed", matches=n_matches, mode="rgbd")
        inl = est.inliers
        coverage = min(grid_coverage(src.keypoints[idx_src[inl]], src.image_size, c.coverage_grid),
                       grid_coverage(dst.keypoints[idx_dst[inl]], dst.image_size, c.coverage_grid))
        consistency = self._depth_consistency(est.T_a_b, X[inl], dst, idx_dst[inl])
        colour = colour_consistency(src, idx_src[inl], dst, idx_dst[inl], c.colour_tol)
        T, cov = est.T_a_b, est.covariance
        if invert:
            # est is T_query_match; T_m_q = T_q_m^-1, and a right perturbation of T_q_m
            # is a right perturbation of T_m_q through Ad(T_q_m).
            cov = transform_covariance(cov, T)
            T = np.linalg.inv(T)
        return self._judge(T, cov, est.n_inliers, len(X), est.rmse_px, est.cond, n_matches, "rgbd",
                           c.min_inliers, c.min_inlier_ratio, c.max_reprojection_error_px, None, coverage, consistency,
                           colour)

    def _depth_consistency(self, T_src_dst, X_src, dst: LocalFeatures, idx_dst) -> float:
        """Fraction of inliers whose depth predicted in dst agrees with dst's own depth (NaN: none to compare)."""
        ok = self._usable_depth(dst, idx_dst)
        if not ok.any():
            return float("nan")
        T = np.linalg.inv(T_src_dst)
        z_pred = X_src[ok] @ T[2, :3] + T[2, 3]
        z_meas = dst.depth[idx_dst[ok]].astype(np.float64)
        return float(np.mean(np.abs(z_pred - z_meas) <= self.config.depth_consistency_tol * z_meas))

    def _mono(self, match, im, xm, query, iq, xq, K, n_matches, fallback) -> VerificationResult:
        c = self.config
        x_m, x_q = xm[im], xq[iq]
        est = solve_essential(x_m, x_q, K, c.essential_threshold_px, c.ransac_confidence, c.ransac_max_iters,
                              c.min_sigma_px, c.mono_translation_variance, c.rotation_only_px)
        if est is None:
            return VerificationResult(False, "essential_failed", matches=n_matches, mode="mono", fallback=fallback)
        inl = est.inliers
        return self._judge(est.T_a_b, est.covariance, est.n_inliers, len(x_m), est.rmse_px, est.cond, n_matches,
                           "mono", c.mono_min_inliers, c.mono_min_inlier_ratio, c.mono_max_error_px, fallback,
                           min(grid_coverage(match.keypoints[im[inl]], match.image_size, c.coverage_grid),
                               grid_coverage(query.keypoints[iq[inl]], query.image_size, c.coverage_grid)),
                           float("nan"), colour_consistency(match, im[inl], query, iq[inl], c.colour_tol))

    def _judge(self, T_cam, cov_cam, n_inl, n_tried, rmse, cond, n_matches, mode, min_inl, min_ratio, max_err,
               fallback, coverage, consistency, colour) -> VerificationResult:
        c = self.config
        cov_cam = np.array(cov_cam, np.float64)
        if mode == "mono":  # only the rotation block is fitted; translation variance is set by config
            cov_cam[3:, 3:] *= c.mono_covariance_scale
        else:
            cov_cam *= c.covariance_scale
        T_body, cov_body = camera_to_body(T_cam, cov_cam, c.body_T_camera)
        sd = np.sqrt(np.diag(cov_body))
        ratio = n_inl / max(n_tried, 1)
        if n_inl < min_inl:
            reason = "too_few_inliers"
        elif ratio < min_ratio:
            reason = "low_inlier_ratio"
        elif not rmse <= max_err:
            reason = "high_reprojection_error"
        elif coverage < c.min_inlier_coverage:
            reason = "low_coverage"
        elif consistency < c.min_depth_consistency:  # NaN (nothing to compare) passes
            reason = "depth_inconsistent"
        elif colour < c.min_colour_consistency:
            reason = "colour_inconsistent"
        elif not cond <= c.max_condition:
            reason = "degenerate_geometry"
        elif np.degrees(sd[3:].max()) > (c.max_rotation_std_deg if mode == "rgbd" else c.mono_max_rotation_std_deg) \
                or (mode == "rgbd" and sd[:3].max() > c.max_translation_std_m):
            reason = "uncertain_pose"
        else:
            reason = "ok"
        return VerificationResult(reason == "ok", reason, T_body, cov_body, n_inl, float(ratio), float(rmse), mode,
                                  matches=n_matches, fallback=fallback, coverage=float(coverage),
                                  depth_consistency=float(consistency), colour_consistency=float(colour))
