"""The node's proximity input over DDS: the backend's KeyframePoses, good and bad, and a retracted tie-in.

Yesterday's node saved 6 keyframes; today's node, started from that state, holds them as the older
session and numbers its own on. A stand-in backend publishes airloop_msgs/KeyframePoses on
``airloop_pose_graph/keyframe_poses`` as airloop_pose_graph does: the node ties in when today's
newest keyframe shares a group with yesterday's, un-ties when a later message splits it off, and
every malformed message or pose is counted with its reason on the ``<node>: proximity`` status while
the node keeps serving. (Proximity loops found end to end: test_node_multisession.py.)
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.msg import KeyframePoses  # noqa: E402
from airloop_msgs.srv import SaveState  # noqa: E402
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import Pose  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from airloop_ros.testing import place_image, wait_for  # noqa: E402

PARAMS = dict(verification__enabled=True, training__enabled=False, keyframes__min_distance_m=0.5)


def _drive(probe, eng, t0_s: float, n: int):
    """n keyframes 1 m apart along x, each processed before the next."""
    for i in range(n):
        ns = int((t0_s + i) * 1e9)
        before = eng.stats.counts().get("frames_processed", 0)
        probe.odom(ns, [float(i), 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        probe.image(ns, place_image(i, 0, (60, 80)))
        wait_for(lambda: eng.stats.counts().get("frames_processed", 0) > before, 20, "frame processed")


def _msg(ids, xs, groups, newest, cov=None, poses=None):
    m = KeyframePoses()
    m.header.frame_id = "map"
    m.keyframe_ids = [int(i) for i in ids]
    for x in (xs if poses is None else []):
        p = Pose()
        p.position.x, p.orientation.w = float(x), 1.0
        m.poses.append(p)
    if poses is not None:
        m.poses = poses
    m.groups = [int(g) for g in groups]
    m.newest_keyframe_id = int(newest)
    if cov is not None:
        m.newest_covariance = [float(v) for v in np.asarray(cov, np.float64).reshape(36)]
    return m


def _values(node) -> tuple[int, str, dict]:
    st, = [s for s in node.diagnostics().status if s.name.endswith(": proximity")]
    return st.level, st.message, {kv.key: kv.value for kv in st.values}


def test_backend_map_poses_tie_in_retraction_and_bad_input_are_counted(ros, tmp_path):
    state = tmp_path / "state.ckpt"
    node = ros.airloop(state_path=str(state), **PARAMS)
    probe = ros.probe()
    _drive(probe, node.engine, 10.0, 6)
    assert len(node.engine.db) == 6
    assert probe.call(SaveState, "save_state", path="").success
    ros.remove(node)

    node = ros.airloop(state_path=str(state), load_on_start=True, **PARAMS)
    eng = node.engine
    assert eng.proximity.session_first_id == 6
    _drive(probe, eng, 100.0, 3)  # today's keyframes 6, 7, 8: where yesterday's 0..2 were
    pub = probe.create_publisher(KeyframePoses, "/airloop_pose_graph/keyframe_poses",
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    wait_for(lambda: pub.get_subscription_count() > 0, 20, "the node subscribes to the backend's map poses")

    def send(msg, what):
        n = eng.stats.counts().get("map_pose_messages", 0)
        pub.publish(msg)
        wait_for(lambda: eng.stats.counts().get("map_pose_messages", 0) > n, 20, what)

    ids, xs = list(range(9)), [0, 1, 2, 3, 4, 5, 0, 1, 2]
    level, message, v = _values(node)
    assert v["tied_in"] == "False" and level == DiagnosticStatus.OK
    send(_msg(ids, xs, [0] * 9, 8), "a tie-in")
    level, message, v = _values(node)
    assert v["tied_in"] == "True" and v["keyframes_until_tie_in"] == "3" and v["older_keyframes_placed"] == "6"
    assert message == "tied into the older map"
    # tied: a keyframe where yesterday's 1 was gets yesterday's 1 (and its neighbours) proposed
    assert eng.proximity.propose([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])[0] == 1

    send(_msg(ids, xs, [0] * 6 + [6] * 3, 8), "a retraction")  # the backend split today's segment off
    level, message, v = _values(node)
    assert v["tied_in"] == "False" and v["tie_retractions"] == "1" and level == DiagnosticStatus.WARN
    assert eng.proximity.propose([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]) == []

    send(_msg(ids + [99], xs + [7], [0] * 10, 8), "an unknown keyframe")
    send(_msg(ids, xs, [0] * 8, 8), "arrays of different lengths")
    nan = _msg(ids, xs, [0] * 9, 8)
    nan.poses[2].position.x = float("nan")
    send(nan, "a NaN pose")
    send(_msg(ids, xs, [0] * 9, 8, cov=np.full(36, np.nan)), "a NaN covariance")
    send(_msg(ids, xs, [0] * 9, 8, cov=-np.eye(6)), "a covariance that is not positive semi-definite")
    drops = eng.stats.drops()
    assert drops["map_pose_unknown_keyframe"] == 1 and drops["map_poses_malformed"] == 1
    assert drops["map_pose_invalid"] == 1 and drops["map_pose_bad_covariance"] == 2
    level, message, v = _values(node)
    assert level == DiagnosticStatus.WARN and v["refused.map_pose_bad_covariance"] == "2"
    assert v["tied_in"] == "True" and v["tie_ins"] == "2" and v["keyframes_until_tie_in"] == "3"
    # a bad covariance searches the widest disc (proximity.max_radius_m): yesterday's 4 and 5, 3 and 4 m from
    # today's pose at x = 1, are both proposed; with the covariance known to be small only 4 (within 3.05 m)
    here = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    assert eng.proximity.propose(here, exclude=[0, 1, 2, 3]) == [4, 5]
    send(_msg(ids, xs, [0] * 9, 8, cov=np.eye(6) * 1e-6), "a good covariance")
    assert eng.proximity.propose(here, exclude=[0, 1, 2, 3]) == [4]
    assert all(eng.alive().values())
