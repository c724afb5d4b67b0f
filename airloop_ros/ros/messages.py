"""ROS message fields <-> numbers: stamps and poses, written once for both nodes, the testing
harness, the replay tooling and the benches.

Stamps: ``builtin_interfaces/Time`` <-> integer nanoseconds (:func:`stamp_to_ns`, :func:`ns_to_stamp`)
or float seconds (:func:`stamp_s`, :func:`set_stamp_s`). Poses: ``geometry_msgs/Pose`` <->
``[x, y, z, qx, qy, qz, qw]`` (:func:`pose_to_array`, :func:`fill_pose`); validation is the
receiver's (the pose history, the pose graph), not done here.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time

__all__ = ["fill_pose", "ns_to_stamp", "pose_to_array", "set_stamp_s", "stamp_s", "stamp_to_ns"]

_NS = 1_000_000_000


def stamp_to_ns(t) -> int:
    return int(t.sec) * _NS + int(t.nanosec)


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // _NS), nanosec=int(ns % _NS))


def stamp_s(t) -> float:
    return float(t.sec) + float(t.nanosec) * 1e-9


def set_stamp_s(msg_time, s: float):
    """``msg_time`` (a Time field of a message) set to ``s`` seconds, rounded to the nanosecond."""
    ns = int(round(s * 1e9))
    msg_time.sec, msg_time.nanosec = ns // _NS, ns % _NS
    return msg_time


def pose_to_array(pose) -> np.ndarray:
    """geometry_msgs/Pose -> ``[x, y, z, qx, qy, qz, qw]`` float64."""
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)


def fill_pose(msg_pose, p) -> object:
    """``msg_pose`` (a geometry_msgs/Pose field) set to ``[x, y, z, qx, qy, qz, qw]``."""
    msg_pose.position.x, msg_pose.position.y, msg_pose.position.z = (float(v) for v in p[:3])
    o = msg_pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in p[3:])
    return msg_pose
