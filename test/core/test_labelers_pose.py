"""PoseLabeler on hand-made poses: thresholds, yaw wrap, planar distance, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.memory import (
    NEGATIVE,
    POSITIVE,
    UNKNOWN,
    FrameMeta,
    PoseLabeler,
    stack_metas,
)


def yaw_pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    h = math.radians(yaw_deg) / 2
    return np.array([x, y, 0.0, 0.0, 0.0, math.sin(h), math.cos(h)])


def meta(pose=None, index=None, depth=None, k=0) -> FrameMeta:
    return FrameMeta(id=k, stamp=float(k), pose=pose, index=index, depth=depth)


def test_pose_labeler_hand_made_poses():
    lab = PoseLabeler()  # 20 m / 15 deg positive, 40 m / 15 deg negative
    new = meta(yaw_pose(0, 0, 10.0))
    stored = stack_metas(
        [
            meta(yaw_pose(10, 0, 15.0)),  # 10 m, 5 deg -> positive
            meta(yaw_pose(12, 16, 20.0)),  # 20 m exactly, 10 deg -> not strictly within: unknown
            meta(yaw_pose(30, 0, 10.0)),  # 30 m, 0 deg -> unknown (between)
            meta(yaw_pose(40, 0, 10.0)),  # 40 m -> negative
            meta(yaw_pose(1, 0, 30.0)),  # 20 deg -> negative
            meta(yaw_pose(1, 0, 25.0)),  # exactly 15 deg: not within 15 deg -> negative
            meta(None),  # no pose -> unknown
        ]
    )
    np.testing.assert_array_equal(lab.label(new, stored), [1, -1, -1, 0, 0, 0, -1])
    assert lab.label(new, stored).dtype == np.int8
    assert np.all(lab.label(meta(None), stored) == UNKNOWN)


def test_pose_labeler_yaw_wrap():
    new = meta(yaw_pose(0, 0, 179.0))
    stored = stack_metas([meta(yaw_pose(1, 0, -179.0)), meta(yaw_pose(1, 0, -170.0))])
    # 179 vs -179 is 2 deg apart; 179 vs -170 is 11 deg apart
    np.testing.assert_array_equal(PoseLabeler().label(new, stored), [POSITIVE, POSITIVE])
    # the reference's unwrapped difference (358 / 349 deg) makes both negative
    np.testing.assert_array_equal(PoseLabeler(wrap_yaw=False).label(new, stored), [NEGATIVE, NEGATIVE])


def test_pose_labeler_planar_and_symmetry():
    a = meta(np.r_[0, 0, 0, 0, 0, 0, 1.0])
    b = meta(np.r_[5, 0, 30, 0, 0, 0, 1.0])
    lab3, lab2 = PoseLabeler(10, 15, 20, 45), PoseLabeler(10, 15, 20, 45, planar=True)
    assert lab3.label(a, stack_metas([b]))[0] == NEGATIVE  # 30.4 m in 3-D
    assert lab2.label(a, stack_metas([b]))[0] == POSITIVE  # 5 m in the plane
    rng = np.random.default_rng(0)
    ms = [meta(yaw_pose(*rng.uniform(-30, 30, 2), rng.uniform(-180, 180))) for _ in range(30)]
    lab = PoseLabeler()
    for i in range(len(ms)):
        row = lab.label(ms[i], stack_metas(ms))
        col = [lab.label(ms[j], stack_metas([ms[i]]))[0] for j in range(len(ms))]
        np.testing.assert_array_equal(row, col)


def test_pose_labeler_validation():
    with pytest.raises(ValueError, match="pos_dist_m=50"):
        PoseLabeler(pos_dist_m=50, neg_dist_m=40)
    with pytest.raises(ValueError, match="pos_yaw_deg"):
        PoseLabeler(pos_yaw_deg=20, neg_yaw_deg=15)
    with pytest.raises(ValueError, match="neg_dist_m"):
        PoseLabeler(neg_dist_m=float("nan"))
