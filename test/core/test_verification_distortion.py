"""Lens distortion in verification: the pure raw <-> ideal pixel functions against OpenCV's projection,
bad D refused by name, and distorted views of the synthetic city whose relative pose verifies
accurately with the camera's D and measurably wrong (or refused) without it, for PnP, the
essential matrix and the depth registration."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from airloop_core.geometry import pose_to_matrix, relative_pose, wrap_angle_deg
from airloop_core.verification import (
    NO_DISTORTION,
    FeatureExtractor,
    LocalFeatures,
    UnsupportedDistortion,
    Verifier,
    check_distortion,
    check_distortion_in_image,
    distort_pixels,
    register,
    undistort_pixels,
)
from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA as B
from bags_tools.synth import world

K = np.array([[120.0, 0.0, 79.5], [0.0, 120.0, 59.5], [0.0, 0.0, 1.0]])  # 160x120
PLUMB_BOB = [-0.25, 0.07, 0.0, 0.0, 0.0]   # strong barrel, as a wide-angle webcam's
FISHEYE_K = np.array([[110.0, 0.0, 79.5], [0.0, 110.0, 59.5], [0.0, 0.0, 1.0]])
EQUIDISTANT = [0.1, -0.02, 0.005, -0.001]
SIZE = (120, 160)


def _rays(n, half_fov_deg=40.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.tan(np.radians(half_fov_deg))
    return np.c_[rng.uniform(-t, t, (n, 2)), np.ones(n)]


def _ideal(rays, k):
    return rays[:, :2] / rays[:, 2:] * [k[0, 0], k[1, 1]] + k[:2, 2]


@pytest.mark.parametrize("D", [PLUMB_BOB, [-0.2, 0.05, 0.001, -0.002],
                               [-0.3, 0.1, 0.0005, 0.001, -0.02]], ids=["k1k2", "4 coefficients", "tangential"])
def test_plumb_bob_round_trip_with_opencv_projection(D):
    d = check_distortion("plumb_bob", D)
    rays = _rays(500)
    raw, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.asarray(D, float))
    raw = raw.reshape(-1, 2)
    ideal = undistort_pixels(raw, K, d)
    np.testing.assert_allclose(ideal, _ideal(rays, K), atol=1e-6)
    np.testing.assert_allclose(distort_pixels(ideal, K, d), raw, atol=1e-6)
    # the distortion is not small: the test would pass with the identity otherwise
    assert np.abs(raw - _ideal(rays, K)).max() > 5.0


def test_rational_polynomial_round_trip():
    D = [-0.2, 0.05, 0.0005, -0.0003, 0.0, 0.1, 0.01, 0.002]
    d = check_distortion("rational_polynomial", D)
    rays = _rays(500)
    raw, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.asarray(D, float))
    ideal = undistort_pixels(raw.reshape(-1, 2), K, d)
    np.testing.assert_allclose(ideal, _ideal(rays, K), atol=1e-6)


def test_equidistant_round_trip_with_opencv_fisheye():
    d = check_distortion("equidistant", EQUIDISTANT)
    rays = _rays(500, 60.0)
    raw, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), FISHEYE_K,
                                       np.asarray(EQUIDISTANT, float))
    raw = raw.reshape(-1, 2)
    ideal = undistort_pixels(raw, FISHEYE_K, d)
    np.testing.assert_allclose(ideal, _ideal(rays, FISHEYE_K), atol=1e-6)
    np.testing.assert_allclose(distort_pixels(ideal, FISHEYE_K, d), raw, atol=1e-6)
    # the radial law itself: theta_d = theta (1 + k1 theta^2 + ...), r_d = theta_d
    r = np.hypot(rays[:, 0], rays[:, 1])
    th = np.arctan(r)
    th_d = th * (1 + sum(k * th ** (2 * (i + 1)) for i, k in enumerate(EQUIDISTANT)))
    x = (raw - FISHEYE_K[:2, 2]) / FISHEYE_K[0, 0]
    np.testing.assert_allclose(np.hypot(x[:, 0], x[:, 1]), th_d, rtol=1e-9)


@pytest.mark.parametrize("model, D", [("plumb_bob", []), ("plumb_bob", [0.0] * 5), ("", [0.0] * 5),
                                      ("some_vendor_model", [0.0] * 8), ("equidistant", None)])
def test_empty_or_zero_D_is_no_distortion_and_costs_nothing(model, D):
    d = check_distortion(model, D)
    assert d is NO_DISTORTION and d.identity
    pts = np.array([[3.0, 4.0], [100.0, 50.0]], np.float32)
    assert undistort_pixels(pts, K, d) is pts and distort_pixels(pts, K, d) is pts


@pytest.mark.parametrize("model, D, words", [
    ("plumb_bob", [np.nan, 0, 0, 0, 0], "NaN/inf"),
    ("plumb_bob", [0.1, np.inf, 0, 0, 0], "NaN/inf"),
    ("plumb_bob", [0.1, 0.0, 0.0], "plumb_bob takes 4 or 5 coefficients, D has 3"),
    ("rational_polynomial", [0.1] * 5, "rational_polynomial takes 8 or 12 or 14 coefficients, D has 5"),
    ("equidistant", [0.1] * 5, "equidistant takes 4 coefficients, D has 5"),
    ("plumb_bob", ["a", 1, 2, 3, 4], "not numeric"),
])
def test_bad_D_is_a_value_error_naming_what_is_wrong(model, D, words):
    with pytest.raises(ValueError) as ei:
        check_distortion(model, D)
    assert words in str(ei.value) and not isinstance(ei.value, UnsupportedDistortion)


def test_an_unknown_model_with_a_non_zero_D_is_refused_by_name():
    with pytest.raises(UnsupportedDistortion) as ei:
        check_distortion("kannala_brandt8", [0.1, 0.0, 0.0, 0.0])
    assert "kannala_brandt8" in str(ei.value) and "plumb_bob" in str(ei.value)
    assert isinstance(ei.value, ValueError)


def test_a_distortion_that_turns_back_inside_the_image_is_refused_and_beyond_it_has_no_pixel():
    d = check_distortion("plumb_bob", [-0.5, 0.0, 0.0, 0.0, 0.0])  # r (1 - 0.5 r^2) peaks at r = 0.816
    assert d.max_radius == pytest.approx(np.sqrt(2 / 3), rel=1e-2)
    wide = np.array([[60.0, 0, 79.5], [0, 60.0, 59.5], [0, 0, 1]])  # corners at normalised radius 1.67
    why = check_distortion_in_image(d, wide, SIZE)
    assert why is not None and "turns back" in why
    assert check_distortion_in_image(d, np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]]), SIZE) is None
    far = np.array([[79.5 + 60.0 * 1.2, 59.5]])  # a ray at radius 1.2: beyond the turning point
    assert np.isnan(distort_pixels(far, wide, d)).all()
    assert check_distortion_in_image(check_distortion("plumb_bob", PLUMB_BOB), K, SIZE) is None


# ---------------------------------------------------------------- distorted views of the synthetic city
SRC = (240, 320)  # rendered at twice the size, pinhole, then warped into the distorted 160x120 camera


class DistortedCity:
    """Views of the city route seen through a distorted camera (K_d, D): each raw pixel samples the pinhole
    render along its undistorted ray (cv2.undistortPoints to convergence), colour bilinear, depth nearest
    (depth along the optical axis is the ray's, so the depth image stays registered to the raw image)."""

    def __init__(self, model, Kd, D, frames=2000):
        self.env = world.SynthEnvironment(0, "city", frames, size=SRC)
        self.xyz = getattr(self.env, "camera_xyz", self.env.xyz)  # where the images are rendered from
        self.yaw = getattr(self.env, "camera_yaw", self.env.yaw)
        self.Kd, self.D, self.model = Kd, np.asarray(D, float), model
        h, w = SIZE
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        src = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        if model == "equidistant":
            x = cv2.fisheye.undistortPoints(src, Kd, self.D, criteria=crit).reshape(-1, 2)
        else:
            x = cv2.undistortPoints(src, Kd, self.D, criteria=crit).reshape(-1, 2)
        Ks = self.env.K
        self.map_x = (Ks[0, 0] * x[:, 0] + Ks[0, 2]).reshape(h, w).astype(np.float32)
        self.map_y = (Ks[1, 1] * x[:, 1] + Ks[1, 2]).reshape(h, w).astype(np.float32)
        assert self.map_x.min() >= 0 and self.map_x.max() <= SRC[1] - 1  # the render covers the view
        assert self.map_y.min() >= 0 and self.map_y.max() <= SRC[0] - 1

    def view(self, i):
        idx, depth = self.env.caster.render(*self.xyz[i], self.yaw[i])
        img = self.env.appearance.finish(idx, depth)
        return (cv2.remap(img, self.map_x, self.map_y, cv2.INTER_LINEAR),
                cv2.remap(depth, self.map_x, self.map_y, cv2.INTER_NEAREST))

    def pose(self, i):
        """world <- camera body (level, at the lens)."""
        return np.array([*self.xyz[i], 0.0, 0.0, np.sin(self.yaw[i] / 2), np.cos(self.yaw[i] / 2)])

    def turning_pairs(self, n, gap=3):
        """(m, m + gap) pairs turning 8-25 deg: features cross the image, so the distortion does not cancel."""
        out, last = [], -10**9
        for i in range(len(self.yaw) - gap):
            dy = abs(wrap_angle_deg(np.degrees(self.yaw[i + gap] - self.yaw[i])))
            if 8 <= dy <= 25 and i - last >= 60:
                out.append((i, i + gap))
                last = i
        return out[:n]


def _error(T, T_true):
    E = np.linalg.inv(T_true) @ T
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(cv2.Rodrigues(E[:3, :3])[0])))


CAMERAS = {"plumb_bob": (K, PLUMB_BOB), "equidistant": (FISHEYE_K, EQUIDISTANT)}


@pytest.fixture(scope="module", params=list(CAMERAS))
def distorted(request):
    Kd, D = CAMERAS[request.param]
    city = DistortedCity(request.param, Kd, D)
    ext = FeatureExtractor()
    pairs = city.turning_pairs(8)
    feats = {i: ext.extract(*city.view(i)) for pair in pairs for i in pair}
    return city, check_distortion(request.param, D), pairs, feats


def _verify_all(city, dist, pairs, feats, strip_depth=False):
    v = Verifier()
    out = []
    for m, q in pairs:
        fq, fm = feats[q], feats[m]
        if strip_depth:
            fq, fm = (LocalFeatures(f.kind, f.keypoints, f.descriptors, f.image_size, colours=f.colours,
                                    white=f.white) for f in (fq, fm))
        r = v.verify(fq, fm, city.Kd, depth_fallback=False, distortion=dist)
        gt = pose_to_matrix(relative_pose(city.pose(m), city.pose(q)))
        out.append((r, None if r.T_match_query is None else _error(r.T_match_query, gt)))
    return out


def test_rgbd_pose_is_accurate_with_D_and_measurably_wrong_without(distorted):
    city, dist, pairs, feats = distorted
    assert len(pairs) == 8
    with_d = _verify_all(city, dist, pairs, feats)
    without = _verify_all(city, None, pairs, feats)
    accepted = [e for r, e in with_d if r.accepted]
    assert len(accepted) >= 6 and all(r.mode == "rgbd" for r, _ in with_d if r.accepted)
    assert all(t < 0.1 and a < 1.5 for t, a in accepted), accepted
    t_with = np.median([t for t, _ in accepted])
    # without D: refused, or off by more than any pose with D, in most pairs; far worse in the median
    wrong = [r for r, e in without if not r.accepted or e[0] > 0.1 or e[1] > 1.5]
    assert len(wrong) >= 4, [e for _, e in without]
    t_without = np.median([e[0] if e is not None else np.inf for _, e in without])
    assert t_without > 4 * t_with, (t_without, t_with)


def _synthetic_views(model, Kd, D, n=400, seed=1):
    """Features of two views of random points through a distorted camera: the query 1.2 m to the right and
    turned 12 deg, raw pixels from OpenCV's own projection (+0.2 px noise), one random descriptor per point."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(2, 10, n)]  # match camera frame
    T_mq = np.eye(4)
    T_mq[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(12.0), 0.0]))[0]
    T_mq[:3, 3] = [1.2, 0.0, 0.3]
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    out = []
    for T in (np.eye(4), T_mq):
        T_cw = np.linalg.inv(T)
        rvec = cv2.Rodrigues(T_cw[:3, :3])[0]
        if model == "equidistant":
            uv, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), rvec, T_cw[:3, 3], Kd, np.asarray(D, float))
        else:
            uv, _ = cv2.projectPoints(X, rvec, T_cw[:3, 3], Kd, np.asarray(D, float))
        uv = uv.reshape(-1, 2) + rng.normal(0, 0.2, (n, 2))
        z = X @ T_cw[2, :3] + T_cw[2, 3]
        out.append((uv, z))
    keep = np.all([(z > 0.5) & (uv[:, 0] > 0) & (uv[:, 0] < SIZE[1] - 1) & (uv[:, 1] > 0)
                   & (uv[:, 1] < SIZE[0] - 1) for uv, z in out], axis=0)
    feats = [LocalFeatures("orb", uv[keep].astype(np.float32), desc[keep], SIZE) for uv, _ in out]
    return feats[0], feats[1], B @ T_mq @ np.linalg.inv(B), int(keep.sum())


@pytest.mark.parametrize("model", list(CAMERAS))
def test_essential_matrix_pose_is_accurate_with_D_and_wrong_or_refused_without(model):
    Kd, D = CAMERAS[model]
    fm, fq, T_true, n = _synthetic_views(model, Kd, D)
    assert n > 100
    v = Verifier()
    r = v.verify(fq, fm, Kd, distortion=check_distortion(model, D))
    assert r.accepted and r.mode == "mono" and r.fallback == "no_depth", r.reason
    _, rot = _error(r.T_match_query, T_true)
    direction = r.T_match_query[:3, 3] / np.linalg.norm(r.T_match_query[:3, 3])
    assert rot < 0.3 and np.degrees(np.arccos(np.clip(direction @ (T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])),
                                                      -1, 1))) < 3.0
    r0 = v.verify(fq, fm, Kd)
    assert not r0.accepted or _error(r0.T_match_query, T_true)[1] > 1.0, (r0.reason, r0.T_match_query)


def test_depth_registration_undistorts_the_depth_pixels(distorted):
    city, dist, pairs, feats = distorted
    good, refused_or_wrong = 0, 0
    for m, q in pairs:
        gt = np.linalg.inv(B) @ pose_to_matrix(relative_pose(city.pose(m), city.pose(q))) @ B  # camera frames
        r1 = register(feats[q].cloud, feats[m].cloud, city.Kd, SIZE, distortion=dist)
        r0 = register(feats[q].cloud, feats[m].cloud, city.Kd, SIZE)
        t1, a1 = _error(r1.T_t_s, gt)
        t0, a0 = _error(r0.T_t_s, gt)
        good += r1.accepted and t1 < 0.05 and a1 < 0.5
        refused_or_wrong += not r0.accepted or t0 > 0.05 or a0 > 0.5
    assert good >= 5 and refused_or_wrong >= 6, (good, refused_or_wrong)


def test_the_verifier_passes_D_to_its_depth_fallback(distorted):
    """Features that find nothing (none kept): the verifier registers the depth samples, undistorted."""
    city, dist, pairs, feats = distorted
    v = Verifier()
    ok = 0
    for m, q in pairs:
        fq, fm = (LocalFeatures(f.kind, f.keypoints[:0], f.descriptors[:0], f.image_size, depth=f.depth[:0],
                                cloud=f.cloud) for f in (feats[q], feats[m]))
        r = v.verify(fq, fm, city.Kd, distortion=dist)
        assert r.fallback == "too_few_features"
        if r.accepted:
            t, a = _error(r.T_match_query, pose_to_matrix(relative_pose(city.pose(m), city.pose(q))))
            ok += t < 0.05 and a < 0.5
    assert ok >= 5


def test_a_distortion_turning_back_inside_the_image_is_a_bad_intrinsics_rejection(distorted):
    city, _, pairs, feats = distorted
    m, q = pairs[0]
    wide = np.array([[60.0, 0, 79.5], [0, 60.0, 59.5], [0, 0, 1]])
    r = Verifier().verify(feats[q], feats[m], wide, distortion=check_distortion("plumb_bob", [-0.5, 0, 0, 0, 0]))
    assert not r.accepted and r.reason == "bad_intrinsics"
    with pytest.raises(TypeError):
        Verifier().verify(feats[q], feats[m], city.Kd, distortion=[0.1, 0, 0, 0, 0])
