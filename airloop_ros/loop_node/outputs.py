"""The messages the loop-closure node publishes: a keyframe (:func:`keyframe_msg`), a loop candidate
(:func:`candidate_msg`) and its edge marker (:func:`edge_marker`). Their QoS profiles are in
:mod:`airloop_ros.ros.qos`, stamps and poses in :mod:`airloop_ros.ros.messages`.
"""

from __future__ import annotations

import numpy as np
from airloop_msgs.msg import Keyframe, LoopCandidate
from geometry_msgs.msg import Point
from visualization_msgs.msg import Marker, MarkerArray

from airloop_ros.ros.messages import fill_pose, ns_to_stamp

__all__ = ["candidate_msg", "edge_marker", "keyframe_msg"]


def keyframe_msg(kf, frame_id: str) -> Keyframe:
    """One airloop_msgs/Keyframe of a keyframe with a pose (:class:`~airloop_ros.pipeline.records.Matches`):
    identity, stamp, odometry pose and covariance, in the odometry's ``frame_id``."""
    m = Keyframe()
    m.header.stamp = ns_to_stamp(kf.frame.stamp_ns)
    m.header.frame_id = frame_id
    m.keyframe_id = int(kf.keyframe_id)
    m.environment = kf.frame.env
    fill_pose(m.pose.pose, kf.pose)
    if kf.pose_covariance is not None:  # none (PoseStamped odometry): all zero = unknown (Keyframe.msg)
        m.pose.covariance = [float(v) for v in np.asarray(kf.pose_covariance).reshape(36)]
    return m


def candidate_msg(c, frame_id: str) -> LoopCandidate:
    """The airloop_msgs/LoopCandidate of a :class:`~airloop_ros.pipeline.records.Candidate`; ``frame_id``: the
    body frame its relative pose is between."""
    m = LoopCandidate()
    m.header.stamp = ns_to_stamp(c.query_stamp_ns)
    m.header.frame_id = frame_id
    m.query_keyframe_id = int(c.query_id)
    m.query_stamp = ns_to_stamp(c.query_stamp_ns)
    m.match_keyframe_id = int(c.match_id)
    m.match_stamp = ns_to_stamp(c.match_stamp_ns)
    m.similarity = float(np.clip(c.similarity, -1.0, 1.0))
    m.environment = c.environment
    m.model_version = int(c.model_version)
    m.match_model_version = int(c.match_model_version)
    m.query_robot = getattr(c, "query_robot", "")  # empty: this robot (LoopCandidate.msg)
    m.match_robot = getattr(c, "match_robot", "")
    m.source = c.source
    m.verified = bool(c.verified)
    if c.verified:
        fill_pose(m.relative_pose_match_query, c.relative_pose)
        m.covariance = [float(v) for v in np.asarray(c.covariance, np.float64).reshape(36)]
    else:  # appearance only: relative pose identity, covariance zero (see LoopCandidate.msg)
        m.relative_pose_match_query.orientation.w = 1.0
    return m


def edge_marker(c, frame_id: str) -> MarkerArray:
    """A loop candidate's edge (match -> query) as a visualization_msgs line in ``frame_id``."""
    mk = Marker()
    mk.header.frame_id = frame_id
    mk.header.stamp = ns_to_stamp(c.query_stamp_ns)
    mk.ns = "airloop_loops"
    mk.id = int((c.query_id * 101 + c.match_id) % 2**31)  # one marker per edge (int32 id space)
    mk.type = Marker.LINE_LIST
    mk.action = Marker.ADD
    mk.pose.orientation.w = 1.0
    mk.scale.x = 0.05
    mk.color.r, mk.color.g, mk.color.b, mk.color.a = 1.0, 0.2, 0.1, 1.0
    mk.points = [Point(x=float(c.match_pose[0]), y=float(c.match_pose[1]), z=float(c.match_pose[2])),
                 Point(x=float(c.query_pose[0]), y=float(c.query_pose[1]), z=float(c.query_pose[2]))]
    return MarkerArray(markers=[mk])
