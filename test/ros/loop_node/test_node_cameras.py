"""Camera drivers' topics over real DDS: compressed images on image_transport's ``<base>/compressed``,
compressedDepth on ``<depth>/compressedDepth``, CameraInfo's distortion taken or refused with a counted
reason, and a compressed bag written by ``airloop-bags`` replayed into the node as it is."""

from __future__ import annotations

import os
import struct
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage  # noqa: E402

from airloop_core.verification import check_distortion  # noqa: E402
from airloop_ros.testing import latest_status, wait_for  # noqa: E402
from airloop_ros.testing.sensors import verifying_params  # noqa: E402
from airloop_ros.testing.synthetic import place_image  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
T0 = 1_700_000_000 * 10**9


def _jpeg(i):
    ok, buf = cv2.imencode(".jpg", place_image(i, 0, (60, 80)))
    assert ok
    return buf.tobytes()


def test_compressed_images_are_read_on_the_image_transport_topic(ros):
    node = ros.airloop(training__enabled=False, image__compressed=True)  # image.topic: camera/image_raw
    probe = ros.probe()
    eng = node.engine
    # the probe's CompressedImage publisher is on /camera/image_raw/compressed, as image_transport's is
    wait_for(lambda: probe.pub_compressed.get_subscription_count() > 0, 20, "the node on <base>/compressed")
    assert node.count_subscribers("/camera/image_raw") == 0  # nothing subscribed on the base name itself
    for i in range(3):
        m = CompressedImage(format="rgb8; jpeg compressed bgr8", data=_jpeg(i))
        m.header.stamp = probe.stamp(T0 + i * 10**9)
        probe.pub_compressed.publish(m)
    wait_for(lambda: eng.stats.counts().get("images", 0) == 3, 20, "three compressed images received")
    wait_for(lambda: (latest_status(probe, "inputs") or {}).get("images") == "3", 20, "counted in diagnostics")
    assert not eng.stats.drops()


def _depth_16uc1(mm):
    ok, buf = cv2.imencode(".png", mm.astype(np.uint16))
    return struct.pack("<iff", 0, 0.0, 0.0) + buf.tobytes()


def _depth_32fc1(z, depth_max=10.0, q=100.0):
    a = np.float32(q * (q + 1))
    b = np.float32(1 - a / np.float32(depth_max))
    inv = np.where(z < depth_max, a / z + b, 0).astype(np.uint16)
    ok, buf = cv2.imencode(".png", inv)
    return struct.pack("<iff", 0, a, b) + buf.tobytes()


def test_compressed_depth_is_read_on_the_compressed_depth_topic(ros):
    node = ros.airloop(**verifying_params(depth__compressed=True, depth__tolerance_s=0.01))
    probe = ros.probe()
    eng = node.engine
    pub = probe.create_publisher(CompressedImage, "/camera/depth/image_raw/compressedDepth", RELIABLE)
    wait_for(lambda: pub.get_subscription_count() > 0, 20, "the node on <depth>/compressedDepth")
    assert node.count_subscribers("/camera/depth/image_raw") == 0
    mm = np.full((120, 160), 2500, np.uint16)
    mm[:10] = 0  # no return
    z = np.linspace(0.5, 8.0, 120 * 160, dtype=np.float32).reshape(120, 160)
    msgs = [("16UC1; compressedDepth png", _depth_16uc1(mm)), ("32FC1; compressedDepth png", _depth_32fc1(z)),
            ("16UC1; compressedDepth png", struct.pack("<iff", 0, 0, 0) + b"not a png at all")]
    for i, (fmt, data) in enumerate(msgs):
        m = CompressedImage(format=fmt, data=data)
        m.header.stamp = probe.stamp(T0 + i * 10**9)
        pub.publish(m)
    wait_for(lambda: eng.stats.counts().get("depth_images", 0) == 2
             and eng.stats.drops().get("depth_corrupt_compressed", 0) == 1, 20, "two depth images and one refusal")
    got16 = eng.pairing.take(T0, 0.0)
    np.testing.assert_array_equal(np.isnan(got16), mm == 0)
    np.testing.assert_allclose(got16[mm > 0], 2.5)
    got32 = eng.pairing.take(T0 + 10**9, 0.0)
    assert got32.dtype == np.float32 and np.all(np.abs(got32 - z) < 0.01)
    wait_for(lambda: (latest_status(probe, "verification") or {}).get("depth_images") == "2", 20,
             "depth images in diagnostics")
    wait_for(lambda: (latest_status(probe, "inputs") or {}).get("dropped.depth_corrupt_compressed") == "1", 20,
             "the refusal in diagnostics")


def test_camera_info_distortion_is_taken_and_an_unknown_model_refused_with_a_reason(ros):
    node = ros.airloop(**verifying_params())
    probe = ros.probe()
    eng = node.engine
    pub = probe.create_publisher(CameraInfo, "/camera/camera_info", RELIABLE)
    wait_for(lambda: pub.get_subscription_count() > 0, 20, "the node's CameraInfo subscription")
    K = [120.0, 0.0, 79.5, 0.0, 120.0, 59.5, 0.0, 0.0, 1.0]
    pub.publish(CameraInfo(width=160, height=120, k=K, d=[0.1, 0.0, 0.0, 0.0], distortion_model="kannala_brandt"))
    wait_for(lambda: eng.stats.drops().get("camera_info_distortion_model", 0) == 1, 20, "unknown model refused")
    assert eng.verifier._camera is None
    D = [-0.25, 0.07, 0.001, -0.0005, 0.0]
    pub.publish(CameraInfo(width=160, height=120, k=K, d=D, distortion_model="plumb_bob"))
    wait_for(lambda: eng.verifier._camera is not None, 20, "CameraInfo with D taken")
    assert eng.verifier._camera[2] == check_distortion("plumb_bob", D)
    wait_for(lambda: (latest_status(probe, "inputs") or {}).get("dropped.camera_info_distortion_model") == "1", 20,
             "the refusal in diagnostics")


def test_a_compressed_bag_of_airloop_bags_plays_into_the_node(ros, tmp_path, spawn):
    from bags_tools.frames import write_bag
    from bags_tools.records import FrameRecord

    bag = tmp_path / "compressed"
    n = 5
    write_bag([FrameRecord(stamp=1000.0 + k, env="lab", image=place_image(k, 0, (60, 80)), index=k)
               for k in range(n)], bag, compressed="png", quiet=True)
    node = ros.airloop(training__enabled=False, image__compressed=True)  # the default topic, nothing remapped
    eng = node.engine
    cmd = [sys.executable, "-m", "bags_tools", "play", str(bag), "--clock-hz", "0", "--rate", "10",
           "--wait-for-subscribers", "1", "--quiet"]
    proc = spawn(cmd, cwd=REPO, env=dict(os.environ))
    wait_for(lambda: eng.stats.counts().get("images", 0) == n or proc.poll() not in (None, 0), 30,
             "the bag's images received")
    assert eng.stats.counts().get("images", 0) == n, proc.stderr.read() if proc.poll() is not None else ""
    assert proc.wait(timeout=30) == 0
    assert not eng.stats.drops()
