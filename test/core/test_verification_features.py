"""Local features: pixel frame of the keypoints, depth at keypoints, compact round trip, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from airloop_core.verification.features import FeatureConfig, FeatureExtractor, LocalFeatures, depth_metres
from bags_tools.synth import world
from bags_tools.synth.mounting import AT_BASE


@pytest.fixture(scope="module")
def frame():
    env = world.SynthEnvironment(0, "city", 200, mount=AT_BASE)  # what the image shows, not where from
    image, depth = env.render(40)
    return image, depth, env.K


def test_keypoints_are_in_the_original_pixel_frame_at_any_detection_width(frame):
    image, depth, _ = frame
    h, w = image.shape[:2]
    a = FeatureExtractor(FeatureConfig(detect_width=2 * w)).extract(image)
    b = FeatureExtractor(FeatureConfig(detect_width=4 * w)).extract(image)
    for f in (a, b):
        assert f.keypoints.dtype == np.float32 and f.keypoints.shape[1] == 2
        assert f.image_size == (h, w)
        assert np.all((f.keypoints >= -0.5) & (f.keypoints <= [w - 0.5, h - 0.5]))
    # the same corners found at two detection scales land on the same original pixels
    d = np.linalg.norm(a.keypoints[:, None] - b.keypoints[None], axis=2).min(1)
    assert np.median(d) < 0.75
    assert len(a) > 100


def test_depth_is_sampled_at_each_keypoint_and_masked_at_edges_and_invalid_values(frame):
    image, depth, _ = frame
    depth = depth.copy()
    depth[:, :20] = np.nan  # a band with no depth
    depth[:10, :] = -1.0
    f = FeatureExtractor().extract(image, depth)
    assert f.depth.dtype == np.float32 and f.depth.shape == (len(f),)
    u = np.rint(f.keypoints[:, 0]).astype(int)
    v = np.rint(f.keypoints[:, 1]).astype(int)
    ok = np.isfinite(f.depth)
    assert ok.sum() > 50 and (~ok).sum() > 0
    np.testing.assert_array_equal(f.depth[ok], depth[v[ok], u[ok]])
    assert not ok[(u <= 20) | (v <= 10)].any()  # invalid neighbourhoods never give a depth
    assert np.array_equal(f.valid_depth, ok)


def test_record_is_small_and_round_trips_through_npz(tmp_path, frame):
    image, depth, _ = frame
    f = FeatureExtractor(FeatureConfig(n_features=300, cloud_points=0)).extract(image, depth)
    # per keypoint: (u, v) float32, 32-byte ORB descriptor, float32 depth, RGB; plus the white balance
    assert f.cloud is None
    assert f.nbytes == len(f) * (2 * 4 + 32 + 4 + 3) + 3 * 4 < image.nbytes
    # with the depth sample (the default): at most cloud_points x 5 float32 more
    fc = FeatureExtractor(FeatureConfig(n_features=300, cloud_points=512)).extract(image, depth)
    assert fc.cloud.dtype == np.float32 and fc.cloud.shape == (512, 5)
    assert fc.nbytes == f.nbytes + 512 * 5 * 4 < image.nbytes
    np.savez(tmp_path / "f.npz", **fc.to_arrays())
    with np.load(tmp_path / "f.npz", allow_pickle=False) as z:
        g = LocalFeatures.from_arrays(dict(z))
    assert g.kind == "orb" and g.image_size == f.image_size
    for name in ("keypoints", "descriptors", "depth", "colours", "white", "cloud"):
        np.testing.assert_array_equal(getattr(g, name), getattr(fc, name))
    nodepth = LocalFeatures.from_arrays(dataclasses.replace(fc, depth=None, cloud=None).to_arrays())
    assert nodepth.depth is None and not nodepth.valid_depth.any() and nodepth.cloud is None
    # no depth image, no depth sample
    assert FeatureExtractor().extract(image).cloud is None


def test_colours_are_the_image_colour_at_each_keypoint(frame):
    image, _, _ = frame
    f = FeatureExtractor().extract(image)
    u = np.rint(f.keypoints[:, 0]).astype(int)
    v = np.rint(f.keypoints[:, 1]).astype(int)
    inner = (u > 0) & (v > 0) & (u < image.shape[1] - 1) & (v < image.shape[0] - 1)
    patch = np.mean([image[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=0)
    assert np.abs(f.colours[inner].astype(float) - patch[inner]).max() <= 1.0
    grey = FeatureExtractor().extract(image[..., 0])
    assert grey.colours is None and grey.white is None


def test_sift_is_selectable_with_float_descriptors(frame):
    image, _, _ = frame
    f = FeatureExtractor(FeatureConfig(kind="sift", n_features=200)).extract(image)
    assert f.kind == "sift" and f.descriptors.dtype == np.float32 and f.descriptors.shape[1] == 128
    assert 50 < len(f) <= 200 + 20  # SIFT keeps ties at the cut


def test_uint16_millimetre_depth_and_invalid_values():
    mm = np.array([[0, 1500], [65535, 250]], np.uint16)
    np.testing.assert_allclose(depth_metres(mm), [[np.nan, 1.5], [65.535, 0.25]])
    m = depth_metres(np.array([[np.inf, -2.0], [0.0, 3.0]], np.float32))
    assert np.isnan(m[0]).all() and np.isnan(m[1, 0]) and m[1, 1] == 3.0
    with pytest.raises(ValueError, match="dtype"):
        depth_metres(np.zeros((4, 4), np.int32))


def test_bad_input_is_refused_with_the_reason(frame):
    image, depth, _ = frame
    ex = FeatureExtractor()
    with pytest.raises(ValueError, match="differs"):
        ex.extract(image, depth[:-1])
    with pytest.raises(ValueError, match="uint8"):
        ex.extract(image.astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        ex.extract(image[..., :2])
    with pytest.raises(ValueError, match="kind"):
        FeatureConfig(kind="surf")
    with pytest.raises(ValueError, match="n_features"):
        FeatureConfig(n_features=0)
    with pytest.raises(ValueError, match="descriptors"):
        LocalFeatures("orb", np.zeros((3, 2), np.float32), np.zeros((3, 16), np.uint8), (10, 10))
    blank = ex.extract(np.full((60, 80, 3), 128, np.uint8), np.ones((60, 80), np.float32))
    assert len(blank) == 0 and blank.descriptors.shape == (0, 32) and blank.depth.shape == (0,)
    with pytest.raises(ValueError, match="cloud_points"):
        FeatureConfig(cloud_points=8)
    with pytest.raises(ValueError, match="cloud_points"):
        FeatureConfig(cloud_points=10**6)  # bounded: what the keyframe database keeps per keyframe
    with pytest.raises(ValueError, match="cloud_max_depth_m"):
        FeatureConfig(cloud_max_depth_m=0.0)
    with pytest.raises(ValueError, match="cloud must be float32"):
        LocalFeatures("orb", np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8), (10, 10),
                      cloud=np.zeros((4, 3), np.float32))
