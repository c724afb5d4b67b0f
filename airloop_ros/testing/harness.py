"""Drive the node over real DDS from Python: harness, probe node, waits with deadlines.

Part of the testing API (:mod:`airloop_ros.testing`): used by the node tests, the
benches and the demo. ``RosHarness`` owns an rclpy
context and a SingleThreadedExecutor spinning in a thread (as ``airloop_node`` runs); ``Probe`` publishes
images / odometry / clock and records what the node
publishes. Every wait is a condition polled until a deadline.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Callable

import numpy as np
import rclpy
import rclpy.node
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from airloop_ros.ros.messages import fill_pose, ns_to_stamp, stamp_to_ns

# Small, fast, deterministic node for tests: tiny backbone at 60x80, every frame a keyframe
# on the 1 m-step test route, no autosave.
TINY = {
    "model.backbone": "tiny",
    "model.dim": 64,
    "model.input_height": 60,
    "model.input_width": 80,
    "model.weights": "",
    "training.min_frames": 8,
    "training.snapshot_every_steps": 2,
    "training.steps_per_keyframe": 0.0,   # tests wait on model versions: train freely (test_trainer checks the schedule)
    "keyframes.min_distance_m": 0.5,
    "keyframes.max_interval_s": 0.0,
    "retrieval.min_similarity": 0.996,
    "retrieval.exclude_recent_s": 5.0,
    "retrieval.exclude_recent_keyframes": 3,
    "labels.pos_dist_m": 0.5,
    "labels.pos_yaw_deg": 30.0,
    "labels.neg_dist_m": 2.0,
    "labels.neg_yaw_deg": 60.0,
    # the place images carry no camera info: tests of appearance retrieval check it alone
    # (verification tests turn it back on with depth and CameraInfo)
    "verification.enabled": False,
    "odom.wait_s": 2.0,
    "autosave_period_s": 0.0,
    "diagnostics.period_s": 0.2,
    "torch_threads": 1,
}


# Deadlines are generous on purpose: they only bound how long a failing test
# hangs; on a loaded 2-core machine training steps and DDS discovery slow down
# several-fold. AIRLOOP_TEST_DEADLINE_SCALE tunes them (default 4x).
DEADLINE_SCALE = float(os.environ.get("AIRLOOP_TEST_DEADLINE_SCALE", "4"))


def wait_for(cond: Callable[[], bool], timeout: float = 20.0, what: str = "condition") -> None:
    """Poll ``cond`` until true; fail naming ``what`` after ``timeout`` x DEADLINE_SCALE seconds."""
    timeout *= DEADLINE_SCALE
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


def wait_settled(engine, timeout: float = 20.0, what: str = "worker settled") -> None:
    """Wait until every image the engine accepted has been fully processed.

    A keyframe is counted before its candidates are, so counts read while the
    worker is mid-frame are off by one; this waits for the end of the frame.
    """
    def settled() -> bool:
        counts = engine.stats.counts()
        return counts.get("frames_processed", 0) == counts.get("images", 0)
    wait_for(settled, timeout, what)


class RosHarness:
    """One rclpy context, a SingleThreadedExecutor spinning in a thread, and the nodes added to it."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception:  # shutdown races end the spin; the tests see the effects
            pass

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def remove(self, node):
        self.executor.remove_node(node)
        node.destroy_node()
        self.nodes.remove(node)

    def airloop(self, name: str = "airloop_node", engine_hook=None, **params):
        from airloop_ros.loop_node.node import AirLoopNode
        values = dict(TINY)
        values.update({k.replace("__", "."): v for k, v in params.items()})
        overrides = [Parameter(k, value=v) for k, v in values.items()]
        return self.add(AirLoopNode(name, engine_hook=engine_hook, context=self.context,
                                    parameter_overrides=overrides))

    def probe(self, name: str = "probe"):
        return self.add(Probe(name, self.context))

    def close(self):
        for node in list(self.nodes):
            try:
                self.executor.remove_node(node)
                node.destroy_node()
            except Exception:
                pass
        self.nodes.clear()
        self.executor.shutdown(timeout_sec=5.0)
        rclpy.try_shutdown(context=self.context)
        self._thread.join(10)


class Probe(rclpy.node.Node):
    """Publishes images/odometry/clock, records candidates, diagnostics and LIO-SAM/marker outputs."""

    def __init__(self, name, context, target="/airloop_node"):
        super().__init__(name, context=context)
        from airloop_msgs.msg import LoopCandidate
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import CompressedImage, Image
        from std_msgs.msg import Float64MultiArray
        from visualization_msgs.msg import MarkerArray

        from airloop_ros.ros.qos import CANDIDATE_QOS
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.target = target
        self.pub_image = self.create_publisher(Image, "/camera/image_raw", reliable)
        self.pub_compressed = self.create_publisher(CompressedImage, "/camera/image_raw/compressed", reliable)
        self.pub_odom = self.create_publisher(Odometry, "/odom", reliable)
        self.pub_clock = self.create_publisher(Clock, "/clock", 10)
        self.candidates = []
        self.diagnostics = []
        self.lio = []
        self.markers = []
        self._lock = threading.Lock()
        self.create_subscription(LoopCandidate, f"{target}/loop_candidates", self._keep(self.candidates),
                                 CANDIDATE_QOS)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._keep(self.diagnostics), 50)
        self.create_subscription(Float64MultiArray, "lio_loop/loop_closure_detection", self._keep(self.lio),
                                 CANDIDATE_QOS)
        self.create_subscription(MarkerArray, f"{target}/loop_markers", self._keep(self.markers), CANDIDATE_QOS)

    def _keep(self, store):
        def cb(msg):
            with self._lock:
                store.append(msg)
        return cb

    def got(self, store):
        with self._lock:
            return list(store)

    # ------------------------------------------------------------ publishing helpers
    @staticmethod
    def stamp(ns):
        return ns_to_stamp(ns)

    def image(self, ns, rgb, frame_id="camera", encoding="rgb8"):
        from sensor_msgs.msg import Image
        m = Image()
        m.header.stamp = self.stamp(ns)
        m.header.frame_id = frame_id
        m.height, m.width = rgb.shape[:2]
        m.encoding = encoding
        m.step = rgb.shape[1] * 3
        m.data = np.ascontiguousarray(rgb).tobytes()
        self.pub_image.publish(m)

    def raw_image(self, **fields):
        from sensor_msgs.msg import Image
        self.pub_image.publish(Image(**fields))

    def odom(self, ns, pose, frame_id="odom"):
        from nav_msgs.msg import Odometry
        m = Odometry()
        m.header.stamp = self.stamp(ns)
        m.header.frame_id = frame_id
        fill_pose(m.pose.pose, pose)
        self.pub_odom.publish(m)

    def clock(self, ns):
        from rosgraph_msgs.msg import Clock
        self.pub_clock.publish(Clock(clock=self.stamp(ns)))

    def call(self, srv_type, service, timeout=60.0, **fields):
        """Call ``<target>/<service>`` with request ``fields``; the response (deadline ``timeout``)."""
        cli = self.create_client(srv_type, f"{self.target}/{service}")
        try:
            wait_for(lambda: cli.service_is_ready(), timeout, f"service {service}")
            fut = cli.call_async(srv_type.Request(**fields))
            wait_for(fut.done, timeout, f"response of {service}")
            return fut.result()
        finally:
            self.destroy_client(cli)


def wait_matched(node, probe, timeout: float = 20.0) -> None:
    """Until the node's candidate publisher and the probe's image/odometry publishers have matched.

    Both sides use volatile durability: a candidate published before the
    probe's reader matched is lost, so tests wait for discovery first.
    """
    topic = f"{node.get_fully_qualified_name()}/loop_candidates"
    wait_for(lambda: node.count_subscribers(topic) >= 1 and node.count_publishers("/camera/image_raw") >= 1
             and node.count_publishers("/odom") >= 1, timeout, f"discovery between {topic} and the probe")


def latest_status(probe: Probe, part: str) -> dict | None:
    """key -> value of the newest diagnostics status whose name ends with ``part``."""
    for arr in reversed(probe.got(probe.diagnostics)):
        for st in arr.status:
            if st.name.endswith(part):
                d = {kv.key: kv.value for kv in st.values}
                d["_level"] = int.from_bytes(st.level, "little") if isinstance(st.level, bytes) else int(st.level)
                d["_message"] = st.message
                d["_stamp_ns"] = stamp_to_ns(arr.header.stamp)
                return d
    return None


def drive(probe, engine, route, size_hw=(60, 80), t_offset_ns=0, pace=True, image_fn=None):
    """Publish odometry + image for each route frame; with ``pace`` wait until the node took each image."""
    from airloop_ros.testing.synthetic import place_image
    image_fn = image_fn or (lambda k, v: place_image(k, v, size_hw))
    for stamp, pose, k, v in route:
        ns = int(round(stamp * 1e9)) + t_offset_ns
        before = engine.stats.counts().get("images", 0)
        probe.odom(ns, pose)
        probe.image(ns, image_fn(k, v))
        if pace:
            wait_for(lambda: engine.stats.counts().get("images", 0) > before, 20, f"image at {stamp}")


def play_bag(bag, topics, *args: str, timeout: float = 300.0, what: str = "the replay") -> None:
    """``airloop-bags play BAG --topics ...`` (no /clock, waiting for one reader per topic) as a child
    process until it ends; AssertionError with its stderr when it fails; never left running."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "bags_tools", "play", str(bag), *args, "--topics", *topics, "--clock-hz", "0",
           "--wait-for-subscribers", "1", "--wait-timeout", "60", "--quiet"]
    proc = subprocess.Popen(cmd, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: proc.poll() is not None, timeout, what)
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
