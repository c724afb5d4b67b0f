"""The one pose ground-truth rule: strict on distance and on wrapped yaw, shared by labeler and bench."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.groundtruth import pose_differences, same_place, within
from airloop_core.memory import NEGATIVE, POSITIVE, UNKNOWN, FrameMeta, PoseLabeler, stack_metas


def pose(x, y, yaw_deg, z=0.0):
    h = math.radians(yaw_deg) / 2
    return np.array([x, y, z, 0.0, 0.0, math.sin(h), math.cos(h)])


def test_boundary_is_strict_on_both():
    o = pose(0, 0, 0)
    assert not same_place(o, pose(3, 4, 0), 5.0, 30.0)          # exactly 5 m
    assert same_place(o, pose(3, 4 - 1e-9, 0), 5.0, 30.0)
    assert not same_place(o, pose(0, 0, 30.0), 5.0, 30.0)       # exactly 30 deg (up to rounding below)
    assert same_place(o, pose(0, 0, 29.999), 5.0, 30.0)
    assert not within(5.0, 0.0, 5.0, 30.0) and not within(0.0, 30.0, 5.0, 30.0)
    assert within(np.nextafter(5.0, 0), np.nextafter(30.0, 0), 5.0, 30.0)


def test_yaw_difference_is_wrapped_and_unsigned():
    dist, dyaw = pose_differences(pose(0, 0, 179.0), pose(0, 0, -179.0))
    assert dist == 0.0 and dyaw == pytest.approx(2.0)
    _, raw = pose_differences(pose(0, 0, 179.0), pose(0, 0, -179.0), wrap_yaw=False)
    assert raw == pytest.approx(358.0)
    assert same_place(pose(0, 0, -179.0), pose(0, 0, 179.0), 1.0, 5.0)


def test_planar_and_broadcast_shapes():
    a, b = pose(0, 0, 0), pose(3, 0, 0, z=4.0)
    assert pose_differences(a, b)[0] == pytest.approx(5.0)
    assert pose_differences(a, b, planar=True)[0] == pytest.approx(3.0)
    many = np.stack([pose(k, 0, 0) for k in range(4)])
    assert same_place(many[:, None], many[None, :], 1.5, 10.0).shape == (4, 4)
    np.testing.assert_array_equal(same_place(many, a, 1.5, 10.0), [True, True, False, False])


def test_bad_input_is_named():
    with pytest.raises(ValueError, match=r"poses a must have shape \(\.\.\., 7\)"):
        pose_differences(np.zeros(6), pose(0, 0, 0))
    with pytest.raises(ValueError, match="poses b contains NaN"):
        pose_differences(pose(0, 0, 0), np.full(7, np.nan))
    with pytest.raises(ValueError, match="max_dist_m must be finite"):
        same_place(pose(0, 0, 0), pose(0, 0, 0), float("nan"), 1.0)


def test_labeler_uses_the_rule_at_its_boundaries():
    lab = PoseLabeler(pos_dist_m=5.0, pos_yaw_deg=15.0, neg_dist_m=10.0, neg_yaw_deg=30.0)
    new = FrameMeta(id=0, stamp=0.0, pose=pose(0, 0, 0))
    stored = stack_metas([FrameMeta(id=k + 1, stamp=0.0, pose=p) for k, p in enumerate(
        [pose(3, 4, 0), pose(3, 4 - 1e-9, 0), pose(6, 8, 0), pose(6, 8 - 1e-9, 0), pose(1, 0, 40.0)])])
    # 5 m exactly: not a positive (unknown); just inside: positive; 10 m exactly: negative
    # (not within the negative thresholds); just inside 10 m: unknown; 40 deg: negative.
    np.testing.assert_array_equal(lab.label(new, stored), [UNKNOWN, POSITIVE, NEGATIVE, UNKNOWN, NEGATIVE])
