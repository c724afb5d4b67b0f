"""The node's managed (lifecycle) mode over DDS, driven through its lifecycle services as a
Nav2-style lifecycle manager would: configure loads the state, activate starts processing,
deactivate stops publishing and training, cleanup saves and releases; unmanaged it is active at once."""

from __future__ import annotations

import os

import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402

from airloop_ros.testing import circle_route, drive, place_image, wait_for  # noqa: E402


def _state(probe) -> int:
    return int(probe.call(GetState, "get_state").current_state.id)


def _change(probe, transition: int) -> bool:
    return bool(probe.call(ChangeState, "change_state", transition=Transition(id=transition)).success)


def _publish(probe, route):
    for stamp, pose, k, v in route:
        ns = int(round(stamp * 1e9))
        probe.odom(ns, pose)
        probe.image(ns, place_image(k, v, (60, 80)))


def test_unmanaged_node_is_active_at_once(ros):
    node = ros.airloop()
    probe = ros.probe()
    assert _state(probe) == State.PRIMARY_STATE_ACTIVE
    assert node.engine is not None


def test_managed_node_follows_configure_activate_deactivate_cleanup(ros, tmp_path):
    state = str(tmp_path / "node.ckpt")
    route = circle_route(n_places=12, laps=3.0)
    # yesterday's state: an unmanaged node drives a lap and saves
    first = ros.airloop("yesterday", state_path=state)
    probe = ros.probe()
    drive(probe, first.engine, route[:12])
    saved = first.engine.save_state()
    n_saved = len(first.engine.retrieval.db)
    assert n_saved > 0
    ros.remove(first)

    node = ros.airloop(state_path=state, lifecycle__managed=True, training__enabled=True)
    probe.target = "/airloop_node"
    # unconfigured: no engine, no outputs, the state not read yet
    assert _state(probe) == State.PRIMARY_STATE_UNCONFIGURED
    assert node.engine is None
    assert node.count_publishers("/airloop_node/loop_candidates") == 0

    assert _change(probe, Transition.TRANSITION_CONFIGURE)
    assert _state(probe) == State.PRIMARY_STATE_INACTIVE
    eng = node.engine
    assert len(eng.retrieval.db) == n_saved and eng.learner_version() == saved["model_version"]
    # inactive: inputs are counted, not processed
    _publish(probe, route[12:14])
    wait_for(lambda: eng.stats.counts().get("inputs_while_inactive", 0) >= 4, 20, "inputs counted while inactive")
    assert eng.stats.counts().get("images", 0) == 0

    assert _change(probe, Transition.TRANSITION_ACTIVATE)
    assert _state(probe) == State.PRIMARY_STATE_ACTIVE
    drive(probe, eng, route[12:])
    wait_for(lambda: eng.stats.counts().get("train_steps", 0) > 0, 60, "training while active")

    assert _change(probe, Transition.TRANSITION_DEACTIVATE)
    assert _state(probe) == State.PRIMARY_STATE_INACTIVE
    assert eng.trainer.held
    before = eng.stats.counts().get("inputs_while_inactive", 0)
    _publish(probe, route[:2])
    wait_for(lambda: eng.stats.counts().get("inputs_while_inactive", 0) >= before + 4, 20,
             "inputs counted after deactivate")

    mtime = os.stat(state).st_mtime_ns
    assert _change(probe, Transition.TRANSITION_CLEANUP)
    assert _state(probe) == State.PRIMARY_STATE_UNCONFIGURED
    assert not any(eng.alive().values())   # the engine's threads stopped
    assert os.stat(state).st_mtime_ns > mtime  # cleanup saved what the active phase learned
    wait_for(lambda: node.count_publishers("/airloop_node/loop_candidates") == 0, 20, "outputs released")

    # configure again: the saved state comes back, with the keyframes of the active phase
    assert _change(probe, Transition.TRANSITION_CONFIGURE)
    assert node.engine is not eng and len(node.engine.retrieval.db) > n_saved
    assert _change(probe, Transition.TRANSITION_ACTIVATE)


def test_a_configure_that_fails_leaves_the_node_unconfigured_and_retryable(ros, tmp_path):
    bad = tmp_path / "not_a_state.ckpt"
    bad.write_bytes(b"this is not an AirLoop state")
    node = ros.airloop(state_path=str(bad), lifecycle__managed=True)
    probe = ros.probe()
    assert not _change(probe, Transition.TRANSITION_CONFIGURE)
    assert _state(probe) == State.PRIMARY_STATE_UNCONFIGURED and node.engine is None
    assert node.count_publishers("/airloop_node/loop_candidates") == 0   # nothing half-built left
    # the operator fixes the parameter; configure works now
    from rclpy.parameter import Parameter
    assert node.set_parameters([Parameter("state_path", value=str(tmp_path / "new.ckpt"))])[0].successful
    assert _change(probe, Transition.TRANSITION_CONFIGURE)
    assert _change(probe, Transition.TRANSITION_ACTIVATE)
    assert _state(probe) == State.PRIMARY_STATE_ACTIVE


def test_unmanaged_start_with_a_bad_state_raises_and_leaves_no_node(ros, tmp_path):
    bad = tmp_path / "not_a_state.ckpt"
    bad.write_bytes(b"this is not an AirLoop state")
    with pytest.raises(Exception) as exc:
        ros.airloop(state_path=str(bad))
    assert "not_a_state" in str(exc.value) or "state" in str(exc.value).lower()


def test_managed_backend_loads_on_configure_gates_inputs_and_writes_on_cleanup(ros, tmp_path):
    import numpy as np
    from airloop_msgs.msg import Keyframe
    from rclpy.parameter import Parameter

    from airloop_ros.backend.pose_graph_node import PoseGraphNode
    from airloop_ros.ros.qos import KEYFRAME_QOS

    out = tmp_path / "graph"
    node = ros.add(PoseGraphNode(context=ros.context, parameter_overrides=[
        Parameter("lifecycle.managed", value=True), Parameter("output.dir", value=str(out))]))
    probe = ros.probe()
    probe.target = "/airloop_pose_graph"
    pub = probe.create_publisher(Keyframe, "/airloop_node/keyframes", KEYFRAME_QOS)

    def keyframes(ids):
        for k in ids:
            m = Keyframe(keyframe_id=k, environment="default")
            m.header.frame_id = "odom"
            m.header.stamp.sec = 100 + k
            m.pose.pose.position.x = float(k)
            m.pose.pose.orientation.w = 1.0
            m.pose.covariance = list(np.diag([1e-3] * 6).ravel())
            pub.publish(m)

    assert _state(probe) == State.PRIMARY_STATE_UNCONFIGURED and node.graph is None
    assert _change(probe, Transition.TRANSITION_CONFIGURE)
    wait_for(lambda: pub.get_subscription_count() >= 1, 20, "the backend's keyframe reader")
    keyframes(range(3))   # inactive: counted, not in the graph
    wait_for(lambda: node.counts["inputs_while_inactive"] >= 3, 20, "keyframes counted while inactive")
    assert len(node.graph) == 0
    assert _change(probe, Transition.TRANSITION_ACTIVATE)
    keyframes(range(3, 8))
    wait_for(lambda: len(node.graph) == 5, 20, "keyframes in the graph once active")
    assert _change(probe, Transition.TRANSITION_DEACTIVATE)
    assert _change(probe, Transition.TRANSITION_CLEANUP)   # writes output.dir
    from airloop_core.posegraph.io import read_session
    assert len(read_session(out)[1]) == 5
    # configure again from what cleanup wrote
    assert node.set_parameters([Parameter("graph.load_dir", value=str(out))])[0].successful
    assert _change(probe, Transition.TRANSITION_CONFIGURE)
    assert len(node.graph) == 5
