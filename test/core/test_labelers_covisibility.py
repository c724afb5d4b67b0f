"""sIoU and CovisibilityLabeler on synthetic planes and real TartanAir frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.geometry import pose_to_matrix, quat_to_matrix
from airloop_core.memory import (
    NEGATIVE,
    POSITIVE,
    UNKNOWN,
    CovisibilityLabeler,
    FrameMeta,
    SimilarityMemory,
)
from airloop_core.memory.labelers.depth_camera import TARTANAIR_K, downsample_depth, ned_to_camera_pose
from airloop_core.memory.labelers.surface_iou import probe_grid, siou, siou_batch


def meta(pose=None, index=None, depth=None, k=0) -> FrameMeta:
    return FrameMeta(id=k, stamp=float(k), pose=pose, index=index, depth=depth)


# 80x60 camera with power-of-two focal length so every projection is exact.
K_SYN = np.array([[32.0, 0.0, 40.0], [0.0, 32.0, 30.0], [0.0, 0.0, 1.0]])


PLANE = np.full((60, 80), 2.0, dtype=np.float32)


ID = np.array([0, 0, 0, 0, 0, 0, 1.0])


def test_probe_grid_layout():
    vv, uu = probe_grid(60, 80, 1200)
    assert vv.size == 1200
    assert sorted(set(uu.tolist())) == list(range(1, 80, 2))
    assert sorted(set(vv.tolist())) == list(range(1, 60, 2))
    vv, uu = probe_grid(480, 640, 1200)
    assert sorted(set(uu.tolist())) == list(range(8, 640, 16))


def test_siou_plane_sideways_shift_hand_worked():
    # b shifted 1.25 m along x at depth 2: image shift fx*tx/Z = 20 px = 1/4 width.
    # a's probes at u = 1,3..79 land at u-20: 30 of 40 columns -> Ax = 0.75; they
    # hit b's cell columns 0..11 of 16 -> Ac = 0.75. sIoU = .5625/(1.5-.5625) = 0.6
    b = np.r_[1.25, 0, 0, 0, 0, 0, 1.0]
    for mode in ("symmetric", "reference"):
        for lookup in ("nearest", "max4"):
            s = siou(PLANE, ID, PLANE, b, K_SYN, mode=mode, occlusion_lookup=lookup)
            assert s == pytest.approx(0.6, abs=1e-12)
    # add 0.625 m down (10 px = 1/6 of the height): rows 25/30 and cells 10/12,
    # a1 = a2 = 0.75 * 5/6 = 0.625 -> sIoU = 0.625 / (2 - 0.625) = 5/11
    b = np.r_[1.25, 0.625, 0, 0, 0, 0, 1.0]
    assert siou(PLANE, ID, PLANE, b, K_SYN) == pytest.approx(5 / 11, abs=1e-12)
    assert siou(PLANE, b, PLANE, ID, K_SYN) == pytest.approx(5 / 11, abs=1e-12)


def test_siou_occlusion_hand_worked():
    # same pose; b sees an occluder at 1 m over its left half (u < 40).
    occ = PLANE.copy()
    occ[:, :40] = 1.0
    # 'nearest': a's probes at u < 40 (z = 2 > 1 + 0.01) are occluded: Ax = 20/40,
    # they hit cell columns 8..15 -> Ac = 8/16; reference sIoU = .25/(1-.25) = 1/3
    s = siou(PLANE, ID, occ, ID, K_SYN, mode="reference", occlusion_lookup="nearest")
    assert s == pytest.approx(1 / 3, abs=1e-12)
    # 'max4' also keeps probe u = 39 (its right neighbour u = 40 is at 2 m):
    # Ax = 21/40, Ac = 9/16
    ax, ac = 21 / 40, 9 / 16
    s = siou(PLANE, ID, occ, ID, K_SYN, mode="reference", occlusion_lookup="max4")
    assert s == pytest.approx(ax * ac / (ax + ac - ax * ac), abs=1e-12)
    # symmetric: b's probes (all in front of a's plane) are all valid in a and
    # cover every cell: a1 = (1/2 + 1)/2, a2 = (1 + 1/2)/2 -> 0.75^2/(1.5-0.5625) = 0.6
    s = siou(PLANE, ID, occ, ID, K_SYN, occlusion_lookup="nearest")
    assert s == pytest.approx(0.6, abs=1e-12)


def test_siou_identity_far_and_invalid_depth():
    assert siou(PLANE, ID, PLANE, ID, K_SYN) == 1.0
    far = np.r_[1e4, 0, 0, 0, 0, 0, 1.0]
    assert siou(PLANE, ID, PLANE, far, K_SYN) == 0.0
    back = np.r_[0, 0, 0, 0, 1.0, 0, 0]  # 180 deg about y: looks the other way
    assert siou(PLANE, ID, PLANE, back, K_SYN) == 0.0
    # NaN / zero depth is never covisible, as source or as target. a's top half
    # unknown: Ax(a->b) = Ac(a->b) = 1/2 and b's probes over it fail too,
    # Ax(b->a) = Ac(b->a) = 1/2 -> a1 = a2 = 1/2 -> sIoU = .25 / .75 = 1/3
    for bad in (np.nan, 0.0):
        half = PLANE.copy()
        half[:30] = bad
        assert siou(half, ID, PLANE, ID, K_SYN) == pytest.approx(1 / 3, abs=1e-12)
        assert siou(PLANE, ID, half, ID, K_SYN) == pytest.approx(1 / 3, abs=1e-12)
    with pytest.raises(ValueError, match="mode"):
        siou(PLANE, ID, PLANE, ID, K_SYN, mode="fast")
    with pytest.raises(ValueError, match="depths_b"):
        siou_batch(PLANE, ID, PLANE[None, :30], ID[None], K_SYN)
    with pytest.raises(ValueError, match="intrinsics"):
        siou(PLANE, ID, PLANE, ID, np.eye(2))


def test_siou_batch_equals_single_calls_and_nan_rows():
    rng = np.random.default_rng(5)
    poses = []
    for _ in range(7):
        q = np.r_[rng.normal(scale=0.1, size=3), 1.0]
        poses.append(np.r_[rng.normal(scale=0.6, size=3), q / np.linalg.norm(q)])
    poses.append(np.full(7, np.nan))
    poses = np.array(poses)
    depths = np.stack([PLANE + rng.uniform(0, 1, PLANE.shape).astype(np.float32) for _ in poses])
    a_pose = np.r_[0.1, -0.2, 0.0, 0, 0, 0, 1.0]
    got = siou_batch(PLANE, a_pose, depths, poses, K_SYN, chunk=3)
    assert np.isnan(got[-1])
    ref = [siou(PLANE, a_pose, depths[k], poses[k], K_SYN) for k in range(7)]
    np.testing.assert_allclose(got[:-1], ref, rtol=0, atol=1e-15)
    assert np.all((got[:-1] > 0) & (got[:-1] < 1))
    # symmetric mode is exactly symmetric
    back = [siou(depths[k], poses[k], PLANE, a_pose, K_SYN) for k in range(7)]
    np.testing.assert_allclose(back, ref, rtol=0, atol=1e-15)


def test_downsample_depth_keeps_geometry():
    rng = np.random.default_rng(2)
    depth = rng.uniform(1, 5, (480, 640)).astype(np.float32)
    small, ks = downsample_depth(depth, TARTANAIR_K, 8)
    assert small.shape == (60, 80) and small.dtype == np.float32
    # small pixel (j, i) is full pixel (4 + 8j, 4 + 8i): both back-project to one point
    for i, j in [(0, 0), (13, 71), (59, 79)]:
        z = float(small[i, j])
        assert z == depth[4 + 8 * i, 4 + 8 * j]
        p_small = [(j - ks[0, 2]) / ks[0, 0] * z, (i - ks[1, 2]) / ks[1, 1] * z]
        p_full = [(4 + 8 * j - 320) / 320 * z, (4 + 8 * i - 240) / 320 * z]
        np.testing.assert_allclose(p_small, p_full, rtol=1e-12)


def test_ned_to_camera_pose_axes():
    cam = ned_to_camera_pose("1 2 3 0 0 0 1")
    np.testing.assert_allclose(cam[:3], [1, 2, 3])
    R = quat_to_matrix(cam[3:])
    # optical z (forward) = NED x, optical x (right) = NED y, optical y (down) = NED z
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # body yawed 90 deg (facing NED y = east): the camera looks east
    h = math.radians(90) / 2
    cam = ned_to_camera_pose(np.array([[0, 0, 0, 0, 0, math.sin(h), math.cos(h)]]))
    assert cam.shape == (1, 7)
    np.testing.assert_allclose(quat_to_matrix(cam[0, 3:]) @ [0, 0, 1], [0, 1, 0], atol=1e-12)
    with pytest.raises(ValueError, match="7 numbers"):
        ned_to_camera_pose("1 2 3")


def load_tartanair(shared_data):
    root = shared_data / "tartanair_office2_tiny"
    lines = (root / "pose_left.txt").read_text().strip().splitlines()
    poses = [ned_to_camera_pose(line) for line in lines]
    depths = [np.load(root / "depth_left" / f"{k:06d}_left_depth.npy") for k in range(2)]
    return depths, poses


def test_siou_real_tartanair_frames(shared_data):
    depths, poses = load_tartanair(shared_data)
    small = [downsample_depth(d, TARTANAIR_K, 8) for d in depths]
    ks = small[0][1]
    d0, d1 = small[0][0], small[1][0]
    # a frame with itself: every probe is covisible
    assert siou(d0, poses[0], d0, poses[0], ks) == pytest.approx(1.0)
    assert siou(depths[0], poses[0], depths[0], poses[0], TARTANAIR_K, mode="reference",
                occlusion_lookup="nearest") == pytest.approx(1.0)
    # the two real frames are 7.5 cm apart with a ~1 deg turn: high but below 1,
    # symmetric by construction
    s01 = siou(d0, poses[0], d1, poses[1], ks)
    s10 = siou(d1, poses[1], d0, poses[0], ks)
    assert s01 == s10
    assert 0.9 < s01 < 1.0  # 0.988 measured (80x60, max4)
    s_ref = siou(depths[0], poses[0], depths[1], poses[1], TARTANAIR_K, mode="reference", occlusion_lookup="nearest")
    assert 0.9 < s_ref < 1.0  # 0.940 measured (640x480, reference algorithm)
    # far / transformed poses: no overlap
    far = poses[1].copy()
    far[:3] += 5000.0 * (quat_to_matrix(far[3:]) @ [1.0, 0, 0])  # 5 km to the camera's right
    assert siou(d0, poses[0], d1, far, ks) == 0.0
    T = pose_to_matrix(poses[1])
    T[:3, :3] = T[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turned 180 deg about its y axis
    from airloop_core.geometry import matrix_to_pose

    assert siou(d0, poses[0], d1, matrix_to_pose(T), ks) == 0.0
    # the raw NED body pose is the wrong convention: it must not look like a match of itself
    raw0 = np.array([float(v) for v in (shared_data / "tartanair_office2_tiny" / "pose_left.txt").read_text().split()[:7]])
    assert siou(d0, raw0, d0, poses[0], ks) < 0.5


def test_covisibility_labeler_on_real_frames_and_memory(shared_data):
    depths, poses = load_tartanair(shared_data)
    lab = CovisibilityLabeler()  # TartanAir K, stride 8, paper thresholds 0.7 / 0.1
    assert lab.depth_shape == (60, 80)
    with pytest.raises(ValueError, match=r"\(480, 640\)"):
        lab.prepare_depth(depths[0][:100])
    far = poses[1].copy()
    far[:3] += 5000.0
    m = SimilarityMemory(3, (4, 4, 3), np.uint8, lab)
    frames = [(depths[0], poses[0]), (depths[1], poses[1]), (depths[1], far), (None, poses[0])]
    for k, (d, p) in enumerate(frames):
        m.push(np.zeros((4, 4, 3), np.uint8), FrameMeta(id=k, stamp=float(k), pose=p, depth=d))
    # slot 0 now holds frame 3 (no depth): all its relations are unknown
    S = m.relations
    assert m.meta(0).depth is None and m.meta(1).depth.shape == (60, 80)
    assert np.all(S[0] == UNKNOWN) and np.all(S[:, 0] == UNKNOWN)
    assert S[1, 2] == NEGATIVE and S[2, 1] == NEGATIVE
    m2 = SimilarityMemory(3, (4, 4, 3), np.uint8, lab)
    for k, (d, p) in enumerate(frames[:2]):
        m2.push(np.zeros((4, 4, 3), np.uint8), FrameMeta(id=k, stamp=float(k), pose=p, depth=d))
    assert m2.relations[0, 1] == POSITIVE


def test_covisibility_adaptive_thresholds():
    lab = CovisibilityLabeler(adaptive=True)
    assert lab.thresholds(np.linspace(0, 1, 11)) == pytest.approx((0.1, 0.7))  # q90 = 0.9 clamped
    assert lab.thresholds(np.full(5, 0.2)) == pytest.approx((0.2, 0.4))  # q90 clamped up to 0.4
    assert lab.thresholds(np.full(5, np.nan)) == (0.1, 0.7)  # nothing known: fixed fallback
    fixed = CovisibilityLabeler()
    assert fixed.thresholds(np.linspace(0, 1, 11)) == (0.1, 0.7)
    with pytest.raises(ValueError, match="neg_siou"):
        CovisibilityLabeler(pos_siou=0.1, neg_siou=0.7)


def test_frustum_culling_is_exact():
    from airloop_core.memory.labelers import surface_iou

    rng = np.random.default_rng(9)
    depth = (PLANE[None] + rng.uniform(0, 3, (1, 60, 80))).astype(np.float32)
    vv, uu = probe_grid(60, 80, 1200)
    kx = ((uu - K_SYN[0, 2]) / K_SYN[0, 0]).astype(np.float32)
    ky = ((vv - K_SYN[1, 2]) / K_SYN[1, 1]).astype(np.float32)
    X, Y, Z, ok = surface_iou._backproject(depth, vv * 80 + uu, kx, ky)
    n = 400
    q = rng.normal(size=(n, 4))
    q[: n // 2] = np.r_[0, 0, 0, 1.0] + 0.15 * q[: n // 2]  # half near-identity
    poses = np.c_[rng.normal(scale=2.0, size=(n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)]
    R, t = surface_iou._rel_transform(quat_to_matrix(ID[3:])[None], ID[None, :3],
                                      quat_to_matrix(poses[:, 3:]), poses[:, :3])
    tgts = np.repeat(depth, n, axis=0)
    tmax = surface_iou._max4_map(tgts)
    keep = surface_iou._visible_mask(X, Y, Z, ok, R, t, K_SYN, 60, 80)
    assert 0.05 < 1 - keep.mean() < 0.5  # both culled and kept pairs occur (16 % culled)
    ax, ac = surface_iou._directional(X, Y, Z, ok, R, t, tgts, tmax, K_SYN, (16, 12), 0.01)
    ax0, ac0 = surface_iou._project(X, Y, Z, ok, R, t, tgts, tmax, K_SYN, (16, 12), 0.01)
    np.testing.assert_array_equal(ax, ax0)
    np.testing.assert_array_equal(ac, ac0)
    assert np.all(ax0[~keep] == 0) and np.any(ax0[keep] > 0)
