"""Keyframe selection thresholds and id stability."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.geometry import rotation_angle_deg
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector


def pose(x=0.0, yaw_deg=0.0, roll_deg=0.0):
    h = math.radians(yaw_deg) / 2
    r = math.radians(roll_deg) / 2
    # yaw about z then roll about x: q = qz * qx
    qz = np.array([0, 0, math.sin(h), math.cos(h)])
    qx = np.array([math.sin(r), 0, 0, math.cos(r)])
    x1, y1, z1, w1 = qz
    x2, y2, z2, w2 = qx
    q = [w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
         w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2]
    return np.array([x, 0, 0, *q])


def test_rotation_angle():
    assert rotation_angle_deg(pose()[3:], pose(yaw_deg=30)[3:]) == pytest.approx(30)
    assert rotation_angle_deg(pose()[3:], -pose()[3:]) == pytest.approx(0)  # q and -q
    assert rotation_angle_deg(pose()[3:], pose(roll_deg=20)[3:]) == pytest.approx(20)


def test_distance_rotation_and_time_triggers():
    s = KeyframeSelector(min_distance_m=1.0, min_rotation_deg=20.0, max_interval_s=10.0)
    assert s.consider(0.0, pose(0.0)) == 0  # first frame
    assert s.consider(1.0, pose(0.9)) is None  # 0.9 m < 1 m
    assert s.consider(2.0, pose(1.0)) == 1  # 1.0 m from keyframe 0
    assert s.consider(3.0, pose(1.0, yaw_deg=19)) is None
    assert s.consider(4.0, pose(1.0, yaw_deg=21)) == 2
    assert s.consider(5.0, pose(1.0, yaw_deg=21, roll_deg=25)) == 3  # full 3-D angle, not just yaw
    assert s.consider(14.9, pose(1.0, yaw_deg=21, roll_deg=25)) is None
    assert s.consider(15.0, pose(1.0, yaw_deg=21, roll_deg=25)) == 4  # 10 s since keyframe 3


def test_motion_is_measured_from_last_keyframe_not_last_frame():
    s = KeyframeSelector(min_distance_m=1.0, min_rotation_deg=0, max_interval_s=0)
    assert s.consider(0.0, pose(0.0)) == 0
    ids = [s.consider(0.1 * i, pose(0.3 * i)) for i in range(1, 8)]
    # positions 0.3, 0.6, 0.9, 1.2, 1.5, 1.8, 2.1: only 1.2 is >= 1 m from keyframe 0;
    # 2.1 is 0.9 m from keyframe 1 (at 1.2), so the next keyframe is at 2.4.
    assert ids == [None, None, None, 1, None, None, None]
    assert s.consider(0.8, pose(2.4)) == 2


def test_min_interval_caps_rate():
    s = KeyframeSelector(min_distance_m=0.1, min_rotation_deg=0, max_interval_s=0, min_interval_s=0.5)
    assert s.consider(0.0, pose(0)) == 0
    assert s.consider(0.4, pose(5)) is None  # moved a lot but too soon
    assert s.consider(0.5, pose(5)) == 1


def test_poseless_frames_trigger_only_on_time():
    s = KeyframeSelector(min_distance_m=1.0, min_rotation_deg=10, max_interval_s=2.0)
    assert s.consider(0.0, None) == 0
    assert s.consider(1.0, None) is None
    assert s.consider(2.0, None) == 1
    # the first posed frame after pose-less keyframes has nothing to compare with: keyframe
    assert s.consider(2.5, pose(0)) == 2
    assert s.consider(3.0, None) is None
    assert s.consider(3.5, pose(0.5)) is None  # compared against the pose at kf 2
    assert s.consider(3.6, pose(1.5)) == 3


def test_ids_are_sequential_and_survive_state_roundtrip():
    s = KeyframeSelector(max_interval_s=1.0, next_id=41)
    assert [s.consider(float(t), None) for t in range(3)] == [41, 42, 43]
    d = s.state_dict()
    s2 = KeyframeSelector(max_interval_s=1.0)
    s2.load_state_dict(d)
    assert s2.consider(0.0, None) == 44
    s3 = KeyframeSelector(max_interval_s=1.0, next_id=100)
    s3.load_state_dict(d)  # never goes back to ids already handed out
    assert s3.next_id == 100


def test_reset_and_bad_input():
    s = KeyframeSelector(max_interval_s=1.0)
    assert s.consider(10.0, None) == 0
    with pytest.raises(ValueError, match="older"):
        s.consider(5.0, None)
    s.reset()
    assert s.consider(5.0, None) == 1
    with pytest.raises(ValueError, match="finite"):
        s.consider(float("inf"), None)
    with pytest.raises(ValueError, match="pose"):
        s.consider(6.0, np.array([0, 0, 0, 0, 0, 0, np.nan]))
    with pytest.raises(ValueError, match="zero norm"):
        s.consider(6.0, np.zeros(7))
    with pytest.raises(ValueError, match="at least one"):
        KeyframeSelector(0, 0, 0)
    with pytest.raises(ValueError, match="min_distance_m"):
        KeyframeSelector(min_distance_m=-1)
    with pytest.raises(ValueError, match="uint64"):
        KeyframeSelector(next_id=2**64)
