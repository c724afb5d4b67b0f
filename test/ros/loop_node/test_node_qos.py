"""Every sensor input matches reliable and best-effort publishers over DDS (REP 2003 sensor data).

A reliable reader never matches a best-effort writer; drivers and VIO front ends often publish
best effort. Each case publishes image, depth, odometry and CameraInfo with one reliability from
its own node and checks that the node took each of them.
"""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy

from airloop_ros.testing import wait_for


def _publish_all(pub, ns, stamp):
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CameraInfo, Image
    img = Image(height=60, width=80, encoding="rgb8", step=240,
                data=np.random.default_rng(ns).integers(0, 255, 60 * 240, dtype=np.uint8).tobytes())
    depth = Image(height=60, width=80, encoding="32FC1", step=320, data=np.full((60, 80), 3.0, np.float32).tobytes())
    info = CameraInfo(height=60, width=80, k=[40.0, 0.0, 40.0, 0.0, 40.0, 30.0, 0.0, 0.0, 1.0])
    odom = Odometry()
    odom.pose.pose.orientation.w = 1.0
    odom.pose.pose.position.x = ns * 1e-9
    for m, frame in ((img, "camera"), (depth, "camera"), (info, "camera"), (odom, "odom")):
        m.header.stamp = stamp(ns)
        m.header.frame_id = frame
    pub["odom"].publish(odom)
    pub["info"].publish(info)
    pub["depth"].publish(depth)
    pub["image"].publish(img)


@pytest.mark.parametrize("reliability", [ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT],
                         ids=["reliable", "best_effort"])
def test_every_sensor_input_matches_both_reliabilities(ros, reliability):
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CameraInfo, Image
    node = ros.airloop(verification__enabled=True, depth__topic="/camera/depth/image_raw",
                           camera_info__topic="/camera/camera_info")
    probe = ros.probe("qos_probe")
    qos = QoSProfile(depth=10, reliability=reliability)
    pub = {"image": probe.create_publisher(Image, "/camera/image_raw", qos),
           "depth": probe.create_publisher(Image, "/camera/depth/image_raw", qos),
           "info": probe.create_publisher(CameraInfo, "/camera/camera_info", qos),
           "odom": probe.create_publisher(Odometry, "/odom", qos)}
    # matched means the reader and writer QoS are compatible: a reliable reader would never match
    for name, p in pub.items():
        wait_for(lambda p=p: p.get_subscription_count() >= 1, 20, f"the node's reader of {name} matching")
    engine = node.engine
    ns = 1_700_000_000_000_000_000
    k = 0

    def took_all():
        nonlocal k
        _publish_all(pub, ns + k * 100_000_000, probe.stamp)
        k += 1
        counts = engine.stats.counts()
        return (counts.get("images", 0) >= 1 and counts.get("depth_images", 0) >= 1
                and "odometry" in node._last_arrival and engine.verifier._camera is not None)

    wait_for(took_all, 30, f"image, depth, odometry and CameraInfo over {reliability.name}")


def test_a_best_effort_replay_of_a_synthetic_bag_finds_verified_loops(ros, tmp_path):
    """`airloop-bags play --best-effort` into the node: every data topic best effort, loops verified."""
    from airloop_ros.replay.bag_replay import PLAY_TOPICS, render_bag
    from airloop_ros.testing import play_bag
    from airloop_ros.testing.sensors import verifying_params

    bag = tmp_path / "bag"
    render_bag(bag, seed=7, envs=["city"], frames_per_env=90, odom_noise=0.0)
    node = ros.airloop(**verifying_params())
    probe = ros.probe()
    play_bag(bag, [t for t in PLAY_TOPICS if t != "/airloop/environment"], "--best-effort",
             what="the best-effort replay")
    eng = node.engine
    wait_for(lambda: eng.stats.counts().get("keyframes", 0) >= 10 and len(eng.verifier.queue) == 0, 60,
             "keyframes from best-effort odometry")
    wait_for(lambda: any(c.verified for c in probe.got(probe.candidates)), 60, "a verified loop")
    # best effort may lose a message around discovery; nearly every frame found its odometry
    c = eng.stats.counts()
    assert c.get("frames_without_pose", 0) <= 0.05 * c["frames_processed"], c
