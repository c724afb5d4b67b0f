"""The bounded transform tree: chains composed either way round, unknown frames, cycles, bounds, bad edges."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.frame_tree import FrameLookupError, FrameTree
from airloop_core.geometry import matrix_to_pose, pose_to_matrix


def _pose(x, y, z, yaw_deg=0.0, roll_deg=0.0):
    """A pose with a yaw, then a roll (so that the rotations do not commute along a chain)."""
    h, r = np.deg2rad(yaw_deg) / 2, np.deg2rad(roll_deg) / 2
    qz = np.array([0.0, 0.0, np.sin(h), np.cos(h)])
    qx = np.array([np.sin(r), 0.0, 0.0, np.cos(r)])
    R = pose_to_matrix([0, 0, 0, *qz])[:3, :3] @ pose_to_matrix([0, 0, 0, *qx])[:3, :3]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [x, y, z]
    return matrix_to_pose(T)


# a robot: odom -> base_link -> camera_link -> camera_optical_frame, and base_link -> lidar
EDGES = {("odom", "base_link"): _pose(5.0, -2.0, 0.0, 40.0),
         ("base_link", "camera_link"): _pose(0.3, 0.1, 1.2, 5.0, 3.0),
         ("camera_link", "camera_optical_frame"): np.array([0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]),
         ("base_link", "lidar"): _pose(-0.2, 0.0, 1.6, -90.0)}


def _tree(**kw):
    t = FrameTree(**kw)
    for (parent, child), pose in EDGES.items():
        assert t.set(parent, child, pose, static=parent != "odom") is None
    return t


def _T(parent, child):
    return pose_to_matrix(EDGES[(parent, child)])


def test_a_chain_composes_down_and_up_the_tree():
    t = _tree()
    expect = _T("base_link", "camera_link") @ _T("camera_link", "camera_optical_frame")
    np.testing.assert_allclose(t.lookup("base_link", "camera_optical_frame"), expect, atol=1e-12)
    # the other way round: the inverse
    np.testing.assert_allclose(t.lookup("camera_optical_frame", "base_link"), np.linalg.inv(expect), atol=1e-12)
    # through a common ancestor that is neither frame: lidar <- optical
    lidar_T_opt = np.linalg.inv(_T("base_link", "lidar")) @ expect
    np.testing.assert_allclose(t.lookup("lidar", "camera_optical_frame"), lidar_T_opt, atol=1e-12)
    np.testing.assert_allclose(t.lookup("camera_optical_frame", "lidar"), np.linalg.inv(lidar_T_opt), atol=1e-12)
    np.testing.assert_array_equal(t.lookup("lidar", "lidar"), np.eye(4))
    # the chain through /tf (odom -> base_link) says so; the mount alone is all static
    assert t.lookup_with_source("base_link", "camera_optical_frame")[1] is True
    assert t.lookup_with_source("odom", "camera_optical_frame")[1] is False
    # a point in the optical frame lands where the chain puts it
    p = np.array([1.0, -0.5, 4.0, 1.0])
    np.testing.assert_allclose(t.lookup("odom", "camera_optical_frame") @ p,
                               _T("odom", "base_link") @ expect @ p, atol=1e-12)


def test_the_latest_edge_wins_and_leading_slashes_are_dropped():
    t = _tree()
    assert t.set("/base_link", "camera_link", _pose(0.5, 0.0, 1.0)) is None
    expect = pose_to_matrix(_pose(0.5, 0.0, 1.0)) @ _T("camera_link", "camera_optical_frame")
    np.testing.assert_allclose(t.lookup("base_link", "/camera_optical_frame"), expect, atol=1e-12)
    assert len(t) == 5 and t.parent("camera_link") == "base_link"


def test_unknown_and_unconnected_frames_are_lookup_errors():
    t = _tree()
    with pytest.raises(FrameLookupError, match="'nowhere' is not in the transform tree") as e:
        t.lookup("base_link", "nowhere")
    assert e.value.reason == "unknown_frame"
    assert t.set("map", "other_robot", _pose(1.0, 0.0, 0.0)) is None
    with pytest.raises(FrameLookupError, match="not connected") as e:
        t.lookup("other_robot", "camera_optical_frame")
    assert e.value.reason == "not_connected"


def test_a_cycle_is_refused_and_the_tree_stays():
    t = _tree()
    before = t.lookup("odom", "camera_optical_frame")
    assert t.set("camera_optical_frame", "odom", _pose(0.0, 0.0, 1.0)) == "cycle"   # odom is its ancestor
    assert t.set("camera_link", "base_link", _pose(0.0, 0.0, 1.0)) == "cycle"
    assert t.set("lidar", "lidar", _pose(0.0, 0.0, 1.0)) == "self_transform"
    assert t.refused == {"cycle": 2, "self_transform": 1}
    np.testing.assert_array_equal(t.lookup("odom", "camera_optical_frame"), before)
    assert t.parent("odom") is None and t.parent("base_link") == "odom"


@pytest.mark.parametrize("pose, reason", [
    ([0.0, float("nan"), 0.0, 0.0, 0.0, 0.0, 1.0], "non_finite"),
    ([0.0, 0.0, float("inf"), 0.0, 0.0, 0.0, 1.0], "non_finite"),
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "bad_quaternion"),
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5], "bad_quaternion"),     # far from unit: a broken sender
    ([0.0, 0.0, 0.0, float("nan"), 0.0, 0.0, 1.0], "non_finite"),
])
def test_bad_transforms_are_refused_and_counted(pose, reason):
    t = _tree()
    before = t.lookup("base_link", "camera_optical_frame")
    assert t.set("base_link", "camera_link", pose) == reason
    assert t.refused == {reason: 1}
    np.testing.assert_array_equal(t.lookup("base_link", "camera_optical_frame"), before)
    # within the tolerance a quaternion is normalised, as tf2 takes it
    assert t.set("base_link", "camera_link", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.005]) is None
    np.testing.assert_allclose(t.lookup("base_link", "camera_link"), np.eye(4), atol=1e-12)


def test_frames_and_names_are_bounded():
    t = FrameTree(max_frames=4, max_name_bytes=16)
    assert t.set("a", "b", _pose(1, 0, 0)) is None
    assert t.set("b", "c", _pose(1, 0, 0)) is None
    assert t.set("c", "d", _pose(1, 0, 0)) is None
    assert t.set("d", "e", _pose(1, 0, 0)) == "too_many_frames"
    assert t.set("a", "d", _pose(2, 0, 0)) is None   # known frames: re-parenting adds none
    assert t.set("a", "x" * 17, _pose(1, 0, 0)) == "frame_name_too_long"
    assert t.set("a", "é" * 9, _pose(1, 0, 0)) == "frame_name_too_long"   # 18 bytes in UTF-8
    assert t.set("", "b", _pose(1, 0, 0)) == "frame_empty"
    assert t.refused == {"too_many_frames": 1, "frame_name_too_long": 2, "frame_empty": 1}
    assert len(t) == 4 and "e" not in t
    np.testing.assert_allclose(t.lookup("a", "d")[:3, 3], [2, 0, 0])
    with pytest.raises(ValueError, match="max_frames"):
        FrameTree(max_frames=1)


def test_tf_edges_reads_any_tfmessage_shaped_object():
    from types import SimpleNamespace as NS

    from airloop_core.frame_tree import tf_edges
    t = NS(header=NS(frame_id="base_link"), child_frame_id="camera_link",
           transform=NS(translation=NS(x=0.3, y=0.1, z=1.2), rotation=NS(x=0.0, y=0.0, z=0.0, w=1.0)))
    (parent, child, pose), = tf_edges(NS(transforms=[t]))
    assert (parent, child) == ("base_link", "camera_link")
    np.testing.assert_array_equal(pose, [0.3, 0.1, 1.2, 0.0, 0.0, 0.0, 1.0])
    assert tf_edges(NS(transforms=[])) == []
