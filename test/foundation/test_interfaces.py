"""airloop_msgs over real DDS between two processes (the foundation's proof)."""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

PEERS = Path(__file__).with_name("peers.py")


def _load_peers():
    spec = importlib.util.spec_from_file_location("airloop_foundation_peers", PEERS)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _slots(msg):
    """Every field of a message, recursively, as plain Python values."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {name: _slots(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    if hasattr(msg, "tolist"):
        return msg.tolist()
    return msg


@pytest.fixture
def ros_context():
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.shutdown(context=context)


def test_domain_id_is_private_to_this_run(ros_domain_id):
    assert os.environ["ROS_DOMAIN_ID"] == str(ros_domain_id)
    assert 1 <= ros_domain_id < 200


def test_loop_candidate_crosses_processes_intact(ros_context, spawn):
    from airloop_msgs.msg import LoopCandidate

    expected = _load_peers().reference_candidate()
    node = rclpy.create_node("airloop_test_subscriber", context=ros_context)
    received = []
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(LoopCandidate, "/airloop_test/loop_candidates", received.append, qos)
    executor = rclpy.executors.SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)

    proc = spawn([sys.executable, str(PEERS), "publish_candidate"])
    deadline = time.monotonic() + 60
    while not received and time.monotonic() < deadline and proc.poll() in (None, 0):
        executor.spin_once(timeout_sec=0.1)
    proc.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr.read()
    node.destroy_node()

    assert len(received) == 1
    got = received[0]
    assert _slots(got) == _slots(expected)
    assert got.query_keyframe_id == 2**63 + 12345
    assert got.covariance.tolist() == [i * 0.5 for i in range(36)]
    assert got.relative_pose_match_query.orientation.z == pytest.approx(0.6)
    assert got.environment == "meadow_winter" and got.verified is True


def _call(node, executor, client, request, timeout=30.0):
    assert client.wait_for_service(timeout_sec=timeout), f"service {client.srv_name} not available"
    future = client.call_async(request)
    deadline = time.monotonic() + timeout
    while not future.done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    assert future.done(), f"no response from {client.srv_name}"
    return future.result()


def test_services_round_trip(ros_context, spawn):
    from airloop_msgs.srv import BeginEnvironment, LoadState, SaveState

    proc = spawn([sys.executable, str(PEERS), "serve"])
    assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
    node = rclpy.create_node("airloop_test_client", context=ros_context)
    executor = rclpy.executors.SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)

    save = node.create_client(SaveState, "/airloop_test/save_state")
    resp = _call(node, executor, save, SaveState.Request(path="/tmp/state.pt", include_memory=True))
    assert resp.success and resp.path == "/tmp/state.pt"
    assert resp.model_version == 1000 + len("/tmp/state.pt") + 1

    load = node.create_client(LoadState, "/airloop_test/load_state")
    resp = _call(node, executor, load, LoadState.Request(path="/tmp/state.txt"))
    assert not resp.success and "state.txt" in resp.message

    begin = node.create_client(BeginEnvironment, "/airloop_test/begin_environment")
    resp = _call(node, executor, begin, BeginEnvironment.Request(name="night"))
    assert resp.success and resp.previous == "env_before_night" and resp.model_version == 7
    node.destroy_node()
