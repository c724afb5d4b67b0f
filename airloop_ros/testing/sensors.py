"""Depth, CameraInfo and backend-path publishers beside the probe: drive the node's verification
with world frames (``bags_tools.synth`` records: image, depth, pose, K)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from airloop_msgs.msg import Keyframe
from nav_msgs.msg import Path
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image

from airloop_ros.testing.harness import wait_for
from bags_tools.synth.mounting import MOUNT

__all__ = ["RELIABLE", "Frame", "Sensors", "drive_frames", "ns", "render_route", "verifying_params"]

RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def ns(rec) -> int:
    return int(round(rec.stamp * 1e9))


@dataclass
class Frame:
    """One rendered frame of a ``bags_tools.synth.world.SynthEnvironment``, with its bag stamp."""

    stamp: float
    image: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    K: np.ndarray


def render_route(env, frames: int, t0: float = 1_700_000_000.0, period_s: float = 0.1) -> list[Frame]:
    """The first ``frames`` frames of ``env``'s route, stamped ``t0 + k * period_s`` (10 Hz by default);
    ``pose``: base_link's (the camera rides on it at ``env.mount``)."""
    return [Frame(t0 + period_s * i, *env.render(i), env.poses[i].copy(), env.K.copy()) for i in range(frames)]


class Sensors:
    """Depth, CameraInfo and Path publishers beside the harness probe, with the node's subscriptions matched."""

    def __init__(self, probe, node, verifying=True):
        self.probe = probe
        self.depth = probe.create_publisher(Image, "/camera/depth/image_raw", RELIABLE)
        self.info = probe.create_publisher(CameraInfo, "/camera/camera_info", RELIABLE)
        self.path = probe.create_publisher(Path, "/airloop_pose_graph/path", RELIABLE)
        self.keyframes = []
        probe.create_subscription(Keyframe, "/airloop_node/keyframes", self.keyframes.append, RELIABLE)
        wait_for(lambda: (not verifying or self.depth.get_subscription_count() > 0
                          and self.info.get_subscription_count() > 0)
                 and probe.pub_image.get_subscription_count() > 0 and probe.pub_odom.get_subscription_count() > 0,
                 20, "the node's subscriptions")

    def camera_info(self, K, width=160, height=120):
        m = CameraInfo(width=width, height=height)
        m.k = [float(v) for v in np.asarray(K, np.float64).reshape(9)]
        self.info.publish(m)

    def depth_image(self, stamp_ns, z, encoding="32FC1"):
        m = Image(height=z.shape[0], width=z.shape[1], encoding=encoding, step=z.shape[1] * z.itemsize)
        m.header.stamp = self.probe.stamp(stamp_ns)
        m.data = np.ascontiguousarray(z).tobytes()
        self.depth.publish(m)


def drive_frames(sensors, eng, recs, depth=True):
    """Odometry, depth and image of each frame; each keyframe verified before the next frame is sent."""
    for r in recs:
        before = eng.stats.counts().get("frames_processed", 0)
        sensors.probe.odom(ns(r), r.pose)
        if depth:
            sensors.depth_image(ns(r), r.depth.astype(np.float32))
            d0 = eng.stats.counts().get("depth_images", 0)
            wait_for(lambda: eng.stats.counts().get("depth_images", 0) > d0, 20, "depth taken")
        sensors.probe.image(ns(r), r.image)
        wait_for(lambda: eng.stats.counts().get("frames_processed", 0) > before, 20, "frame processed")
        wait_for(lambda: eng.verifier.pending() == 0, 30, "verification done")


def verifying_params(**kw):
    """Node parameters for verification tests: full-size input, every match tried, no training; the
    synthetic world's camera mount as the parameter (these tests send no tf; its bags carry it)."""
    base = dict(model__input_height=120, model__input_width=160, retrieval__min_similarity=-1.0,
                retrieval__exclude_recent_s=3.0, keyframes__min_distance_m=0.5, training__enabled=False,
                depth__wait_s=5.0, verification__enabled=True,
                verification__body_T_camera=MOUNT.body_T_camera_pose7)
    base.update(kw)
    return base
