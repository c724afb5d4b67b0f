"""The QoS profile of every topic the two nodes (and their tests, benches and demo) read or write.

One home, so that a reader and its writer cannot drift apart.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ["CANDIDATE_QOS", "ENVIRONMENT_QOS", "ENV_READER_QOS", "FLEET_QOS", "INFO_QOS", "KEYFRAME_QOS",
           "OUT_QOS", "SENSOR_INFO_QOS", "SENSOR_ODOM_QOS", "TF_QOS", "TF_STATIC_QOS"]

CANDIDATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
KEYFRAME_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
# Volatile: a robot joining later learns the others' places from their keyframes to come, not from a replay
# of old ones (each writer would otherwise hold its history of large messages for every late joiner).
FLEET_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
INFO_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE)
# The backend's outputs (~/path, ~/map_to_odom, ~/keyframe_poses, /diagnostics).
OUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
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
# What tf2 uses: /tf_static latched (its broadcaster publishes once), /tf volatile (TransformBroadcaster's
# default, so listeners built with tf2's defaults match the backend's broadcast).
TF_STATIC_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
