"""What the loop-closure node's topics carry: their QoS profiles and the message conversions.

Stamps and poses in and out (:func:`stamp_to_ns`, :func:`pose_msg_to_array`, :func:`ns_to_stamp`),
and the messages the node publishes: a keyframe (:func:`keyframe_msg`), a loop candidate
(:func:`candidate_msg`) and its edge marker (:func:`edge_marker`). The node
(:mod:`airloop_ros.node`) creates the subscriptions and publishers with these profiles.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import Marker, MarkerArray

from airloop_msgs.msg import Keyframe, LoopCandidate

__all__ = ["CANDIDATE_QOS", "ENVIRONMENT_QOS", "ENV_READER_QOS", "FLEET_QOS", "INFO_QOS", "KEYFRAME_QOS",
           "SENSOR_INFO_QOS", "SENSOR_ODOM_QOS", "TF_QOS", "TF_STATIC_QOS", "candidate_msg", "edge_marker",
           "keyframe_msg", "ns_to_stamp", "pose_msg_to_array", "stamp_to_ns"]

CANDIDATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
KEYFRAME_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
# Volatile: a robot joining later learns the others' places from their keyframes to come, not from a replay
# of old ones (each writer would otherwise hold its history of large messages for every late joiner).
FLEET_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
INFO_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE)
# Sensor inputs are read best effort (REP 2003 sensor data): a best-effort reader matches both
# best-effort and reliable writers, a reliable reader only reliable ones (drivers and VIO front ends
# often publish best effort). Odometry keeps a deep queue: images wait for it.
SENSOR_ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
SENSOR_INFO_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
# Latched: the environment is a state, not an event; a late subscriber needs the current one.
# Publishers keep the last name only (a late joiner must not replay old switches); the node's
# reader queues a few so that quick switches are not lost while an image is being decoded.
ENVIRONMENT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
ENV_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)

# What tf2's listeners use: /tf_static latched (its broadcaster publishes once), /tf volatile.
TF_STATIC_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)


def stamp_to_ns(t) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def pose_msg_to_array(pose) -> np.ndarray:
    """geometry_msgs/Pose -> ``[x, y, z, qx, qy, qz, qw]`` (validated by the pose history, not here)."""
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def keyframe_msg(kf, frame_id: str) -> Keyframe:
    """One airloop_msgs/Keyframe of a keyframe with a pose (:class:`~airloop_ros.records.Matches`):
    identity, stamp, odometry pose and covariance, in the odometry's ``frame_id``."""
    m = Keyframe()
    m.header.stamp = ns_to_stamp(kf.frame.stamp_ns)
    m.header.frame_id = frame_id
    m.keyframe_id = int(kf.keyframe_id)
    m.environment = kf.frame.env
    p = kf.pose
    m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z = (float(v) for v in p[:3])
    o = m.pose.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in p[3:])
    if kf.pose_covariance is not None:  # none (PoseStamped odometry): all zero = unknown (Keyframe.msg)
        m.pose.covariance = [float(v) for v in np.asarray(kf.pose_covariance).reshape(36)]
    return m


def candidate_msg(c, frame_id: str) -> LoopCandidate:
    """The airloop_msgs/LoopCandidate of a :class:`~airloop_ros.records.Candidate`; ``frame_id``: the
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
        p = c.relative_pose
        rp = m.relative_pose_match_query
        rp.position.x, rp.position.y, rp.position.z = (float(v) for v in p[:3])
        rp.orientation.x, rp.orientation.y, rp.orientation.z, rp.orientation.w = (float(v) for v in p[3:])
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
