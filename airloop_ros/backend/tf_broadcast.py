"""The pose-graph backend's ``/tf`` broadcast of the map <- odom correction.

:class:`TfBroadcaster` publishes map_frame -> the odometry frame (the value of ``~/map_to_odom``)
every 1 / ``tf.publish_rate_hz`` s on the steady clock, stamped with the newest odometry stamp plus
``tf.future_dating_s`` (read at each broadcast: a runtime parameter); nothing before the first
odometry message (see :mod:`airloop_ros.backend.pose_graph_node`).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from rclpy.clock import Clock, ClockType

from airloop_ros.ros.messages import set_stamp_s
from airloop_ros.ros.qos import TF_QOS
from airloop_ros.settings.backend import BackendTfConfig

__all__ = ["TfBroadcaster", "map_to_odom_msg"]


def map_to_odom_msg(tf, map_frame: str, odom_frame: str, stamp: float, correction: np.ndarray):
    """``tf`` (a geometry_msgs/TransformStamped) filled: map_frame <- ``odom_frame`` = ``correction``
    ([x y z qx qy qz qw]) at ``stamp``."""
    tf.header.frame_id = map_frame
    tf.child_frame_id = odom_frame
    set_stamp_s(tf.header.stamp, stamp)
    tr = tf.transform.translation
    tr.x, tr.y, tr.z = (float(v) for v in correction[:3])
    r = tf.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in correction[3:])
    return tf


class TfBroadcaster:
    """The backend's ``/tf`` publisher and timer (none when ``tf.enabled`` is false or the rate 0).

    ``newest_odom()``: the newest odometry stamp (None before the first); ``transform(stamp)``: the
    map <- odom TransformStamped at a stamp; ``active()``: whether the node is active."""

    def __init__(self, node, cfg: BackendTfConfig, newest_odom: Callable[[], float | None],
                 transform: Callable[[float], object], active: Callable[[], bool]):
        self.cfg = cfg
        self.newest_odom, self.transform, self.active = newest_odom, transform, active
        self.pub = None
        if cfg.enabled and cfg.publish_rate_hz > 0:
            from tf2_msgs.msg import TFMessage

            self._TFMessage = TFMessage
            self.pub = node.create_publisher(TFMessage, "/tf", TF_QOS)
            # Steady clock: like diagnostics, it must run while a bag (use_sim_time) is paused.
            node.create_timer(1.0 / cfg.publish_rate_hz, self.broadcast, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def broadcast(self) -> None:
        # No odometry yet: no stamp that means anything to a listener, so nothing (as slam_toolbox).
        newest = self.newest_odom()
        if newest is None or not self.active():
            return
        self.pub.publish(self._TFMessage(transforms=[self.transform(newest + self.cfg.future_dating_s)]))
