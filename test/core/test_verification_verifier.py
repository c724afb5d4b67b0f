"""The verifier on real rendered revisits and on real TartanAir frames: accept with the true body
pose, reject look-alikes with a reason, fall back to monocular, survive bad input."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from airloop_core.geometry import pose_to_matrix, relative_pose, wrap_angle_deg
from airloop_core.memory.labelers.depth_camera import TARTANAIR_K, ned_to_camera_pose
from airloop_core.verification import (
    DEPTH_FALLBACK_REASONS,
    FALLBACKS,
    REASONS,
    FeatureConfig,
    FeatureExtractor,
    LocalFeatures,
    Verifier,
    VerifierConfig,
)
from bags_tools.synth import world
from bags_tools.synth.mounting import AT_BASE, MOUNT

N_FRAMES = 500


def _errors(T_est, T_true):
    E = np.linalg.inv(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(cv2.Rodrigues(E[:3, :3])[0])))


@pytest.fixture(scope="module")
def scene():
    """Seed-0 meadow: features of revisit pairs (same place, >= 10 s apart) and of far-apart pairs; the
    camera at the base's centre (a monocular translation is then the unit direction it saw)."""
    env = world.SynthEnvironment(0, "meadow_summer", N_FRAMES, mount=AT_BASE)
    P, yaw = env.poses, np.degrees(env.yaw)
    d = np.linalg.norm(P[:, None, :2] - P[None, :, :2], axis=2)
    dy = np.abs(wrap_angle_deg(yaw[:, None] - yaw[None]))
    later = np.arange(N_FRAMES)[None] - np.arange(N_FRAMES)[:, None] > 100
    m, q = np.nonzero((d < 1.0) & (dy < 10) & later)
    revisits = list(zip(m[::10][:8].tolist(), q[::10][:8].tolist()))
    m, q = np.nonzero((d > 25) & later)
    far = list(zip(m[::997][:6].tolist(), q[::997][:6].tolist()))
    ext = FeatureExtractor()
    cache = {}
    for i in sorted({i for pair in revisits + far for i in pair}):
        cache[i] = ext.extract(*env.render(i))
    return env, cache, revisits, far


def _gt(env, m, q):
    return pose_to_matrix(relative_pose(env.poses[m], env.poses[q]))


@pytest.mark.parametrize("depth_fallback", [False, True], ids=["features", "features_then_depth"])
def test_revisits_are_accepted_with_the_ground_truth_body_pose(scene, depth_fallback):
    env, f, revisits, _ = scene
    v = Verifier(VerifierConfig(depth_fallback=depth_fallback))
    accepted = 0
    for m, q in revisits:
        r = v.verify(f[q], f[m], env.K)
        assert r.reason in REASONS and r.time_s > 0
        if not r.accepted:
            continue
        accepted += 1
        te, re = _errors(r.T_match_query, _gt(env, m, q))
        assert te < 0.5 and re < 5.0, (m, q, te, re)
        assert r.reason == "ok" and r.mode in ("rgbd", "depth")
        if r.mode == "depth":  # only after the features found no evidence either way
            assert depth_fallback and r.fallback in DEPTH_FALLBACK_REASONS
        else:
            assert r.fallback is None
            assert r.inliers >= v.config.min_inliers and r.inlier_ratio >= v.config.min_inlier_ratio
            assert r.reprojection_rmse_px <= v.config.max_reprojection_error_px
        np.testing.assert_allclose(pose_to_matrix(r.pose7), r.T_match_query, atol=1e-9)
        c = r.covariance
        assert c.shape == (6, 6) and np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() > 0
    assert accepted >= len(revisits) // 2


def test_far_apart_pairs_are_rejected_with_a_named_reason(scene):
    env, f, _, far = scene
    v = Verifier()
    for m, q in far:
        r = v.verify(f[q], f[m], env.K)
        assert not r.accepted and r.reason in REASONS and r.reason != "ok"


def _first_accepted(scene, verifier=None):
    env, f, revisits, _ = scene
    v = verifier or Verifier()
    for m, q in revisits:
        r = v.verify(f[q], f[m], env.K)
        if r.accepted:
            return m, q, r
    pytest.fail("no revisit accepted")


def test_covariance_grows_when_there_are_fewer_inliers(scene):
    env, f, _, _ = scene
    m, q, full = _first_accepted(scene)
    keep = np.arange(len(f[q])) % 3 == 0
    thin = dataclasses.replace(f[q], keypoints=f[q].keypoints[keep], descriptors=f[q].descriptors[keep],
                               depth=f[q].depth[keep], colours=f[q].colours[keep])
    lax = Verifier(VerifierConfig(min_inliers=6, min_features=6, min_matches=6, min_inlier_coverage=0.0,
                                  max_translation_std_m=10.0, max_rotation_std_deg=10.0))
    r = lax.verify(thin, f[m], env.K)
    assert r.T_match_query is not None and r.inliers < full.inliers
    assert np.trace(r.covariance[:3, :3]) > np.trace(full.covariance[:3, :3])
    assert np.trace(r.covariance[3:, 3:]) > np.trace(full.covariance[3:, 3:])


def test_query_depth_alone_still_gives_a_metric_pose(scene):
    env, f, _, _ = scene
    m, q, full = _first_accepted(scene)
    r = Verifier().verify(f[q], dataclasses.replace(f[m], depth=None), env.K)
    assert r.mode == "rgbd" and r.T_match_query is not None
    te, re = _errors(r.T_match_query, _gt(env, m, q))
    assert te < 0.5 and re < 5.0


def test_without_depth_it_falls_back_to_monocular(scene):
    env, f, revisits, _ = scene
    v = Verifier()
    fallbacks = 0
    for m, q in revisits:
        r = v.verify(dataclasses.replace(f[q], depth=None, cloud=None), dataclasses.replace(f[m], depth=None, cloud=None),
                     env.K)
        assert r.fallback == "no_depth" and r.fallback in FALLBACKS
        if r.T_match_query is None:
            continue
        assert r.mode == "mono"
        fallbacks += 1
        if r.accepted:
            gt = _gt(env, m, q)
            _, re = _errors(r.T_match_query, gt)
            assert re < 5.0
            # a unit direction, or zero when there was no parallax to tell it
            assert min(abs(np.linalg.norm(r.T_match_query[:3, 3]) - 1), np.linalg.norm(r.T_match_query[:3, 3])) < 1e-6
            d = np.diag(r.covariance)
            assert np.allclose(d[:3], v.config.mono_translation_variance) and np.all(d[3:] < 1e-2)
    assert fallbacks >= 2
    nodepth = Verifier(VerifierConfig(allow_mono=False))
    m, q = revisits[0]
    r = nodepth.verify(dataclasses.replace(f[q], depth=None, cloud=None), dataclasses.replace(f[m], depth=None, cloud=None),
                       env.K)
    assert not r.accepted and r.reason == "no_depth"


def test_invalid_depth_values_count_as_no_depth(scene):
    env, f, revisits, _ = scene
    m, q = revisits[0]
    bad = [dataclasses.replace(f[i], depth=np.full(len(f[i]), v, np.float32)) for i, v in ((q, np.nan), (m, 0.0))]
    r = Verifier().verify(bad[0], bad[1], env.K)
    assert r.fallback == "few_depth_matches" and r.mode in ("mono", None)


@pytest.mark.parametrize("K, what", [
    (np.diag([0.0, 0.0, 1.0]), "zero focal"),
    (np.full((3, 3), np.nan), "NaN"),
    (np.eye(4), "wrong shape"),
    (np.array([[320.0, 0, 320], [0, 320, 240], [0, 0, 1]]), "K of a 640x480 image"),
    (np.array([[-80.0, 0, 79.5], [0, 80, 59.5], [0, 0, 1]]), "negative focal"),
])
def test_bad_intrinsics_are_a_rejection_not_a_crash(scene, K, what):
    env, f, revisits, _ = scene
    m, q = revisits[0]
    r = Verifier().verify(f[q], f[m], K)
    assert not r.accepted and r.reason == "bad_intrinsics", what


def test_bad_features_and_config(scene):
    env, f, revisits, _ = scene
    m, q = revisits[0]
    blank = FeatureExtractor().extract(np.full((120, 160, 3), 90, np.uint8))
    assert Verifier().verify(blank, f[m], env.K).reason == "too_few_features"
    sift = FeatureExtractor(FeatureConfig(kind="sift", n_features=100)).extract(env.render(m)[0])
    with pytest.raises(ValueError, match="sift"):
        Verifier().verify(sift, f[m], env.K)
    with pytest.raises(TypeError, match="LocalFeatures"):
        Verifier().verify(f[q].to_arrays(), f[m], env.K)
    with pytest.raises(ValueError, match="min_inliers"):
        VerifierConfig(min_inliers=0)
    with pytest.raises(ValueError, match="body_T_camera"):
        VerifierConfig(body_T_camera=np.eye(3))
    with pytest.raises(ValueError, match="pnp_threshold_px"):
        VerifierConfig(pnp_threshold_px=float("nan"))
    assert isinstance(LocalFeatures.from_arrays(f[q].to_arrays()), LocalFeatures)


@pytest.fixture(scope="module")
def seasons(condition_pairs):
    """Seed-5 meadow: summer keyframes and the winter frames (every 6th) that revisit one of them
    (<= 1.5 m, 20 deg), and winter frames paired with a summer keyframe >= 8 m away: features of both."""
    summer, winter, revisits, far = condition_pairs(5, "meadow_summer", "meadow_winter", 240)
    revisits, far = revisits[:6], far[:4]
    ext = FeatureExtractor()
    fs = {m: ext.extract(*summer.render(m)) for m in sorted({m for m, _ in revisits + far})}
    fw = {q: ext.extract(*winter.render(q)) for q in sorted({q for _, q in revisits + far})}
    return summer, winter, fs, fw, revisits, far


def test_a_winter_revisit_is_verified_from_depth_when_the_features_find_nothing(seasons):
    summer, winter, fs, fw, revisits, _ = seasons
    features_only = Verifier(VerifierConfig(depth_fallback=False))
    v = Verifier()
    accepted = 0
    for m, q in revisits:
        plain = features_only.verify(fw[q], fs[m], summer.K)
        r = v.verify(fw[q], fs[m], summer.K)
        if plain.accepted or plain.reason not in DEPTH_FALLBACK_REASONS:
            assert r.mode != "depth"  # the feature path's verdict stands
            continue
        assert r.mode == "depth" and r.fallback == plain.reason and r.reason in REASONS
        if not r.accepted:
            continue
        accepted += 1
        # body-frame T_match_query, as the RGB-D path gives it (the default mounting: the camera's body)
        te, re = _errors(r.T_match_query, pose_to_matrix(relative_pose(summer.camera_poses[m],
                                                                        winter.camera_poses[q])))
        assert te < 0.1 and re < 1.0, (m, q, te, re)
        c = r.covariance
        assert c.shape == (6, 6) and np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() > 0
        assert r.overlap >= v.config.registration.min_overlap and r.rmse_m < 0.05
    assert accepted >= 3, f"{accepted} of {len(revisits)} winter revisits verified"
    # without depth samples, or without depth, on either side there is nothing to fall back to
    m, q = revisits[0]
    r = v.verify(dataclasses.replace(fw[q], cloud=None), fs[m], summer.K)
    assert r.mode != "depth" and not r.accepted
    r = v.verify(fw[q], dataclasses.replace(fs[m], depth=None), summer.K)
    assert r.mode != "depth" and not r.accepted


def test_a_winter_frame_of_another_place_is_refused_by_the_depth_fallback_too(seasons):
    summer, winter, fs, fw, _, far = seasons
    v = Verifier()
    for m, q in far:
        r = v.verify(fw[q], fs[m], summer.K)
        assert not r.accepted and r.reason in REASONS and r.reason != "ok", (m, q, r.mode, r.reason)


# TartanAir body is NED (x forward, y right, z down); its optical camera: z = body x, x = body y, y = body z.
NED_BODY_T_CAMERA = np.array([[0.0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]])


def test_real_tartanair_frames_with_depth(shared_data):
    root = shared_data / "tartanair_office2_tiny"
    if not root.is_dir():
        pytest.skip(f"{root} is absent")
    poses = np.loadtxt(root / "pose_left.txt")
    # the mounting used here is the one the covisibility labeler uses
    np.testing.assert_allclose(pose_to_matrix(ned_to_camera_pose(poses[0])),
                               pose_to_matrix(poses[0]) @ NED_BODY_T_CAMERA, atol=1e-9)
    ext = FeatureExtractor(FeatureConfig(n_features=1000))
    feats = []
    for i in range(2):
        rgb = cv2.cvtColor(cv2.imread(str(root / "image_left" / f"{i:06d}_left.png")), cv2.COLOR_BGR2RGB)
        feats.append(ext.extract(rgb, np.load(root / "depth_left" / f"{i:06d}_left_depth.npy")))
    assert feats[0].image_size == (480, 640) and feats[0].valid_depth.sum() > 100
    v = Verifier(VerifierConfig(body_T_camera=NED_BODY_T_CAMERA))
    r = v.verify(feats[1], feats[0], TARTANAIR_K)
    assert r.accepted, r
    te, re = _errors(r.T_match_query, pose_to_matrix(relative_pose(poses[0], poses[1])))
    assert te < 0.1 and re < 2.0, (te, re)
    mono = v.verify(dataclasses.replace(feats[1], depth=None), dataclasses.replace(feats[0], depth=None),
                    TARTANAIR_K)
    assert mono.mode == "mono" and mono.T_match_query is not None
    assert _errors(mono.T_match_query, pose_to_matrix(relative_pose(poses[0], poses[1])))[1] < 2.0


def test_the_worlds_mount_makes_the_verified_pose_the_base_links_and_the_default_is_off_by_it():
    """City revisits (<= 2 m, 30 deg, 10 s apart): given the mount, the verified T_match_query is base_link's;
    the default mounting (camera at the body origin) leaves the mount's lever arm and turn in it."""
    env = world.SynthEnvironment(0, "city", N_FRAMES)
    keys = np.arange(0, N_FRAMES, 3)
    pairs = []
    for q in range(0, N_FRAMES, 5):
        older = keys[keys < q - 100]
        if len(older):
            d = np.linalg.norm(env.poses[older, :2] - env.poses[q, :2], axis=1)
            dy = np.abs(wrap_angle_deg(np.degrees(env.yaw[older] - env.yaw[q])))
            m = int(np.argmin(d + 0.05 * dy))
            if d[m] < 2.0 and dy[m] < 30:
                pairs.append((int(older[m]), q))
    ext = FeatureExtractor()
    f = {i: ext.extract(*env.render(i)) for i in sorted({i for p in pairs for i in p})}
    errors = {}
    for name, B in (("mount", MOUNT.body_T_camera), ("default", None)):
        v = Verifier(VerifierConfig() if B is None else VerifierConfig(body_T_camera=B))
        errors[name] = [_errors(r.T_match_query, _gt(env, m, q))[0]
                        for m, q in pairs if (r := v.verify(f[q], f[m], env.K)).accepted]
    assert len(pairs) >= 15 and len(errors["mount"]) >= 10, (len(pairs), errors)
    assert np.median(errors["mount"]) < 0.05, errors
    assert np.median(errors["default"]) > 2 * np.median(errors["mount"]), errors
