"""CameraInfo's distortion in the verification stage (no DDS): D and its model carried with K, refused with
a counted reason when unusable or of an unknown model, and a distorted route verified at the true pose."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from airloop_core.geometry import quat_normalize, relative_pose
from airloop_core.images import DepthImage
from airloop_core.verification import FeatureExtractor, check_distortion, undistort_pixels
from airloop_ros.pipeline.verifier import scale_intrinsics
from airloop_ros.testing import TINY, wait_for, wait_settled
from bags_tools.synth import world

K = np.array([[120.0, 0.0, 79.5], [0.0, 120.0, 59.5], [0.0, 0.0, 1.0]])  # the distorted camera, 160x120
D = [-0.25, 0.07, 0.0, 0.0, 0.0]
FRAMES = 110


def params(**kw):
    p = dict(TINY)
    p.update({"model.input_height": 120, "model.input_width": 160, "retrieval.min_similarity": -1.0,
              "retrieval.exclude_recent_s": 3.0, "verification.enabled": True, "training.enabled": False,
              "depth.wait_s": 5.0})
    p.update({k.replace("__", "."): v for k, v in kw.items()})
    return p


@pytest.fixture
def make(engines):
    return lambda **kw: engines(params(**kw))


def test_D_and_its_model_travel_with_K(make):
    eng = make()
    assert eng.set_camera_info(K, 160, 120, D, "plumb_bob")
    Kc, size, dist = eng.verifier._camera
    np.testing.assert_array_equal(Kc, K)
    assert size == (120, 160) and dist == check_distortion("plumb_bob", D) and not dist.identity
    # an all-zero or empty D is no distortion, whatever the model says
    assert eng.set_camera_info(K, 160, 120, [0.0] * 5, "a_model_nobody_knows")
    assert eng.verifier._camera[2].identity
    assert eng.set_camera_info(K, 160, 120)
    assert eng.verifier._camera[2].identity
    assert "camera_info_invalid" not in eng.status()["drops"]


@pytest.mark.parametrize("d, model, reason", [
    ([0.1, 0.0, 0.0, 0.0, 0.0], "kannala_brandt8", "camera_info_distortion_model"),
    ([np.nan, 0.0, 0.0, 0.0, 0.0], "plumb_bob", "camera_info_invalid"),
    ([0.1, 0.0, 0.0], "plumb_bob", "camera_info_invalid"),
    ([0.1, 0.0, 0.0, 0.0, 0.0], "equidistant", "camera_info_invalid"),
    ([-0.9, 0.0, 0.0, 0.0, 0.0], "plumb_bob", "camera_info_invalid"),  # turns back inside the image
])
def test_unusable_distortion_is_a_counted_refusal_and_the_camera_before_it_stays(make, d, model, reason):
    eng = make()
    assert not eng.set_camera_info(K, 160, 120, d, model)
    assert eng.verifier._camera is None  # nothing verified as if there were no distortion
    assert eng.status()["drops"][reason] == 1
    assert eng.set_camera_info(K, 160, 120, D, "plumb_bob")
    assert not eng.set_camera_info(K, 160, 120, d, model)
    assert eng.verifier._camera[2] == check_distortion("plumb_bob", D)
    assert eng.status()["drops"][reason] == 2


def test_D_is_the_same_for_the_camera_scaled_to_the_keyframe_image():
    """The stage scales K to the model-size frame and keeps D: distortion acts on normalised coordinates."""
    d = check_distortion("plumb_bob", D)
    raw = np.array([[3.0, 5.0], [150.0, 110.0], [80.0, 20.0]])
    half = scale_intrinsics(K, (120, 160), (60, 80))
    ideal = undistort_pixels(raw, K, d)
    ideal_half = undistort_pixels((raw + 0.5) * 0.5 - 0.5, half, d)
    np.testing.assert_allclose(ideal_half, (ideal + 0.5) * 0.5 - 0.5, atol=1e-6)


def test_other_robots_keyframes_are_not_verified_against_a_distorted_camera(make):
    eng = make()
    stage = eng.verifier
    feats = FeatureExtractor().extract(np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8))
    rec = SimpleNamespace(features=feats, K=K, environment="default")
    assert stage._verify_foreign(feats, "default", rec, K, check_distortion("plumb_bob", D)) is None
    assert eng.stats.counts()["verification_skipped.foreign_camera_distortion"] == 1


# ---------------------------------------------------------------- a distorted route through the engine
@pytest.fixture(scope="module")
def distorted_city():
    """The city route (seed 7, revisits from frame 64) seen through (K, D): a pinhole render at twice the
    size warped along each raw pixel's undistorted ray; poses of the camera body (level, at the lens)."""
    env = world.SynthEnvironment(7, "city", FRAMES, size=(240, 320))
    xyz = getattr(env, "camera_xyz", env.xyz)
    yaw = getattr(env, "camera_yaw", env.yaw)
    u, v = np.meshgrid(np.arange(160.0), np.arange(120.0))
    x = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2), K, np.asarray(D),
                            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)).reshape(-1, 2)
    mx = (env.K[0, 0] * x[:, 0] + env.K[0, 2]).reshape(120, 160).astype(np.float32)
    my = (env.K[1, 1] * x[:, 1] + env.K[1, 2]).reshape(120, 160).astype(np.float32)
    frames = []
    for i in range(FRAMES):
        idx, depth = env.caster.render(*xyz[i], yaw[i])
        img = env.appearance.finish(idx, depth)
        pose = np.array([*xyz[i], 0.0, 0.0, np.sin(yaw[i] / 2), np.cos(yaw[i] / 2)])
        frames.append(SimpleNamespace(stamp=1_700_000_000.0 + 0.1 * i, pose=pose,
                                      image=cv2.remap(img, mx, my, cv2.INTER_LINEAR),
                                      depth=cv2.remap(depth, mx, my, cv2.INTER_NEAREST)))
    return frames


def _ns(r) -> int:
    return int(round(r.stamp * 1e9))


def _run(eng, frames):
    got = []
    eng.on_candidate = got.append
    eng.start()
    for r in frames:
        eng.submit_pose(_ns(r), r.pose)
        eng.submit_depth(_ns(r), DepthImage(r.depth, np.isfinite(r.depth) & (r.depth > 0)))
        eng.submit_image(_ns(r), "camera", r.image)
        wait_settled(eng, what="worker processed the frame")
        wait_for(lambda: eng.verifier.pending() == 0, 60, "verification finished")
    by_stamp = {_ns(r): r for r in frames}
    errors = []
    for c in got:
        gt = relative_pose(by_stamp[c.match_stamp_ns].pose, by_stamp[c.query_stamp_ns].pose)
        dq = abs(float(np.dot(quat_normalize(c.relative_pose[3:]), quat_normalize(gt[3:]))))
        errors.append((float(np.linalg.norm(c.relative_pose[:3] - gt[:3])),
                       float(np.degrees(2 * np.arccos(min(1.0, dq))))))
    return got, errors


def test_a_distorted_route_is_verified_at_the_true_pose_with_the_camera_infos_D_and_off_without(make, distorted_city):
    eng = make()
    assert eng.set_camera_info(K, 160, 120, D, "plumb_bob")
    got, errors = _run(eng, distorted_city)
    assert len(got) >= 5 and all(c.verified for c in got)
    assert all(t < 0.2 and a < 1.5 for t, a in errors), errors
    t_with = np.median([t for t, _ in errors])
    assert t_with < 0.05
    # the same CameraInfo without its D: loops are still accepted, and wrong
    eng = make()
    assert eng.set_camera_info(K, 160, 120)
    got, errors = _run(eng, distorted_city)
    assert len(got) >= 5
    assert np.median([t for t, _ in errors]) > 2 * t_with and max(t for t, _ in errors) > 0.3, errors
