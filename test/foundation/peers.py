"""Peer processes for the foundation tests (run as a separate interpreter).

    python peers.py publish_candidate   # publishes one fully-populated LoopCandidate
    python peers.py serve               # airloop_msgs services that echo their request
"""

from __future__ import annotations

import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy


def reference_candidate():
    """The candidate the test expects, every field set to a distinct non-default value."""
    from airloop_msgs.msg import LoopCandidate

    msg = LoopCandidate()
    msg.header.stamp.sec = 1_700_000_123
    msg.header.stamp.nanosec = 456_789_012
    msg.header.frame_id = "camera_left_optical"
    msg.query_keyframe_id = 2**63 + 12345  # beyond int64 to prove uint64 survives
    msg.query_stamp.sec = 1_700_000_123
    msg.query_stamp.nanosec = 456_789_012
    msg.match_keyframe_id = 77
    msg.match_stamp.sec = 1_699_999_000
    msg.match_stamp.nanosec = 1
    msg.similarity = 0.8125  # exactly representable in float32
    msg.environment = "meadow_winter"
    msg.model_version = 4242
    msg.verified = True
    msg.relative_pose_match_query.position.x = 1.5
    msg.relative_pose_match_query.position.y = -2.25
    msg.relative_pose_match_query.position.z = 0.125
    msg.relative_pose_match_query.orientation.x = 0.0
    msg.relative_pose_match_query.orientation.y = 0.0
    msg.relative_pose_match_query.orientation.z = 0.6
    msg.relative_pose_match_query.orientation.w = 0.8
    msg.covariance = [float(i) * 0.5 for i in range(36)]
    return msg


def publish_candidate() -> int:
    from airloop_msgs.msg import LoopCandidate

    rclpy.init()
    node = rclpy.create_node("airloop_test_publisher")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = node.create_publisher(LoopCandidate, "/airloop_test/loop_candidates", qos)
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            print("no subscriber matched within 30 s", file=sys.stderr)
            return 2
        rclpy.spin_once(node, timeout_sec=0.05)
    pub.publish(reference_candidate())
    ok = pub.wait_for_all_acked(rclpy.duration.Duration(seconds=20))
    node.destroy_node()
    rclpy.shutdown()
    return 0 if ok else 3


def serve() -> int:
    from airloop_msgs.srv import BeginEnvironment, LoadState, SaveState

    rclpy.init()
    node = rclpy.create_node("airloop_test_server")

    def save(req, resp):
        resp.success = bool(req.path)
        resp.message = "" if req.path else "empty path"
        resp.path = req.path
        resp.model_version = 1000 + len(req.path) + (1 if req.include_memory else 0)
        return resp

    def load(req, resp):
        resp.success = req.path.endswith(".pt")
        resp.message = "" if resp.success else f"not a checkpoint: {req.path}"
        resp.model_version = len(req.path)
        return resp

    def begin(req, resp):
        resp.success = bool(req.name)
        resp.previous = "env_before_" + req.name
        resp.model_version = 7
        return resp

    node.create_service(SaveState, "/airloop_test/save_state", save)
    node.create_service(LoadState, "/airloop_test/load_state", load)
    node.create_service(BeginEnvironment, "/airloop_test/begin_environment", begin)
    print("ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit({"publish_candidate": publish_candidate, "serve": serve}[sys.argv[1]]())
