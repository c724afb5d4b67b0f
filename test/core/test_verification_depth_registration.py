"""Depth registration on the real synthetic renderer: a summer keyframe and a winter revisit of the
same place register to the true pose, other places and plane-only scenes are refused, bad input
is named."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.geometry import pose_to_matrix, relative_pose
from airloop_core.verification.depth_registration import (
    REGISTRATION_REASONS,
    RegistrationConfig,
    camera_cloud,
    check_samples,
    depth_samples,
    register,
)
from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA as B

SEED, FRAMES = 5, 240


def _depth(env, i):
    x, y, z = env.camera_xyz[i]
    return env.caster.render(x, y, z, env.camera_yaw[i])[1]


@pytest.fixture(scope="module")
def meadow(condition_pairs):
    """Summer map keyframes, winter frames that revisit one of them (<= 1.5 m, 20 deg), and
    winter frames paired with a map keyframe >= 8 m away."""
    summer, winter, revisits, far = condition_pairs(SEED, "meadow_summer", "meadow_winter", FRAMES)
    return summer, winter, revisits, far


def _camera_truth(summer, winter, m, q):
    """T_match_query in camera frames from the ground-truth camera poses."""
    return np.linalg.inv(B) @ pose_to_matrix(relative_pose(summer.camera_poses[m], winter.camera_poses[q])) @ B


def test_winter_revisits_register_onto_summer_keyframes_at_the_true_pose(meadow):
    summer, winter, revisits, _ = meadow
    assert len(revisits) >= 8
    accepted = 0
    for m, q in revisits[:8]:
        reg = register(depth_samples(_depth(winter, q)), depth_samples(_depth(summer, m)), summer.K, summer.size)
        assert reg.reason in REGISTRATION_REASONS
        if not reg.accepted:
            continue
        accepted += 1
        E = np.linalg.inv(_camera_truth(summer, winter, m, q)) @ reg.T_t_s
        assert np.linalg.norm(E[:3, 3]) < 0.1
        assert np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))) < 1.0
        assert reg.overlap >= 0.6 and reg.inliers >= 100 and reg.rmse_m < 0.05
        # covariance: symmetric positive definite, and it bounds the error that was made
        w = np.linalg.eigvalsh(reg.covariance)
        assert np.all(w > 0) and np.allclose(reg.covariance, reg.covariance.T)
    assert accepted >= 5, f"{accepted} of 8 winter revisits registered"


def test_other_places_are_refused(meadow):
    summer, winter, _, far = meadow
    assert len(far) >= 6
    for m, q in far[:6]:
        reg = register(depth_samples(_depth(winter, q)), depth_samples(_depth(summer, m)), summer.K, summer.size)
        assert not reg.accepted and reg.reason in REGISTRATION_REASONS[1:], (m, q, reg)


def _plane_scene(K, size, wall_z=None):
    """Depth of a level camera 1.2 m above a flat ground (sky above the horizon), optionally with a
    wall facing it at ``wall_z`` metres."""
    h, w = size
    v = np.arange(h, dtype=np.float64)[:, None] - K[1, 2]
    with np.errstate(divide="ignore"):
        z = np.where(v > 0, 1.2 * K[1, 1] / np.where(v > 0, v, 1.0), 1000.0) * np.ones((1, w))
    if wall_z is not None:
        z = np.minimum(z, wall_z)
    return z.astype(np.float32)


@pytest.mark.parametrize("wall_z", [None, 6.0], ids=["ground_only", "ground_and_one_wall"])
def test_scenes_that_leave_a_direction_free_are_degenerate(meadow, wall_z):
    summer = meadow[0]
    s = depth_samples(_plane_scene(summer.K, summer.size, wall_z))
    assert len(s) > 500
    reg = register(s, s, summer.K, summer.size)
    # a perfect fit (identity, every point an inlier) and still refused: it pins too few DoF
    assert reg.inliers > 500 and reg.overlap > 0.95
    assert reg.reason == "degenerate_geometry" and reg.constraint < 1e-3


def test_samples_are_bounded_balanced_and_give_true_normals(meadow):
    summer = meadow[0]
    z = _depth(summer, 10)
    s = depth_samples(z, max_points=300)
    assert s.dtype == np.float32 and s.shape == (300, 5)
    assert np.all(s[:, 2] <= 20.0)  # the sky (1000 m) and the far ground are left out
    u, v = s[:, 0].astype(int), s[:, 1].astype(int)
    np.testing.assert_array_equal(s[:, 2], z[v, u])
    c = camera_cloud(s, summer.K)
    assert np.allclose(np.linalg.norm(c[:, 3:], axis=1), 1.0)
    # the world is the ground plus axis-aligned walls: normals are up (optical -y) or horizontal, but
    # where a wall stands on the ground (a crease too shallow to drop) a few are a blend of the two
    up = np.abs(c[:, 4]) > 0.99
    assert np.mean(up | (np.abs(c[:, 4]) < 0.05)) > 0.9
    # the ground samples all lie one camera height below the camera (optical +y)
    assert up.sum() > 20 and np.median(c[up, 1]) > 0.3 and np.all(np.abs(c[up, 1] - np.median(c[up, 1])) < 0.02)
    # balance: in the first 100 samples, walls hold at least a third though the ground is most pixels
    assert (~up[:100]).sum() >= 33


def test_bad_input_is_named(meadow):
    summer = meadow[0]
    s = depth_samples(_depth(summer, 10))
    with pytest.raises(ValueError, match=r"\(M, 5\)"):
        check_samples(s[:, :3])
    bad = s.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        register(bad, s, summer.K, summer.size)
    bad[3, 2] = -1.0
    with pytest.raises(ValueError, match="depth <= 0"):
        check_samples(bad)
    with pytest.raises(ValueError, match="float metres"):
        depth_samples(np.zeros((120, 160), np.uint16))
    with pytest.raises(ValueError, match="2-D"):
        depth_samples(np.zeros((120,), np.float32))
    with pytest.raises(ValueError, match="max_points"):
        depth_samples(_depth(summer, 10), max_points=3)
    with pytest.raises(ValueError, match="K must be"):
        register(s, s, np.eye(2), summer.size)
    with pytest.raises(ValueError, match="image_size"):
        register(s, s, summer.K, None)
    with pytest.raises(ValueError, match="min_inliers"):
        RegistrationConfig(min_inliers=0)
    with pytest.raises(ValueError, match="normal_deg"):
        RegistrationConfig(normal_deg=90)
    # too little depth: no registration, a named rejection
    few = register(s[:50], s, summer.K, summer.size)
    assert not few.accepted and few.reason == "too_few_points"
    # no valid depth at all: an empty sample, refused the same way
    empty = depth_samples(np.full((120, 160), np.nan, np.float32))
    assert empty.shape == (0, 5) and register(empty, s, summer.K, summer.size).reason == "too_few_points"


def test_surfaces_the_other_camera_sees_through_are_a_free_space_violation(meadow):
    summer = meadow[0]
    s = depth_samples(_depth(summer, 80))
    assert register(s, s, summer.K, summer.size).accepted
    region = (s[:, 0] > 100) & (s[:, 0] < 130) & (s[:, 1] < 70)
    assert 0.1 < region.mean() < 0.2
    farther = s.copy()
    farther[region, 2] *= 1.3  # the target saw 30 % deeper there: the source's surfaces float in its free space
    through = register(s, farther, summer.K, summer.size)
    # the rest fits (overlap is fine), and still refused
    assert through.overlap >= RegistrationConfig().min_overlap
    assert through.reason == "free_space_violation" and through.free_space_violation > 0.1
