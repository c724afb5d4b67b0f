"""A keyed fleet over DDS: a node with fleet.key_file stores the signed keyframes of a robot holding the key,
refuses forged ones before they touch its store, and refuses to start with a key file others can read."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.msg import SharedKeyframe as Msg  # noqa: E402

from airloop_ros.fleet.sharing import FleetStore  # noqa: E402
from airloop_ros.fleet.wire import SharedKeyframe, encode  # noqa: E402
from airloop_ros.ros.stats import Stats  # noqa: E402
from airloop_ros.ros.qos import FLEET_QOS  # noqa: E402
from airloop_ros.testing import latest_status, wait_for  # noqa: E402

KEY = b"dds-fleet-key-0123456789abcdef"
TOPIC = "/airloop/fleet/keyframes"


def _key_file(tmp_path, mode=0o600):
    path = tmp_path / "fleet.key"
    path.write_bytes(KEY + b"\n")
    path.chmod(mode)
    return path


def test_a_keyed_node_stores_signed_keyframes_and_refuses_forged_ones(ros, tmp_path):
    node = ros.airloop(fleet__enabled=True, fleet__robot_id="robot1", fleet__key_file=str(_key_file(tmp_path)),
                       diagnostics__period_s=0.2)
    fleet = node.engine.fleet
    probe = ros.probe()
    pub = probe.create_publisher(Msg, TOPIC, FLEET_QOS)
    wait_for(lambda: pub.get_subscription_count() >= 1, 20, "the node subscribes to the fleet topic")
    robot2 = FleetStore("robot2", fleet.dim, fleet.family, stats=Stats(), key=KEY, session=5)
    sent = []
    robot2.on_share = sent.append

    def keyframe(kid, session=5):
        d = np.random.default_rng(kid).normal(size=fleet.dim).astype(np.float32)
        return SharedKeyframe("robot2", session, kid, 1_700_000_000_000_000_000 + kid * 10**8, "camera", "lab",
                              fleet.family, 1, d / np.linalg.norm(d))

    for kid in range(3):
        robot2._share(keyframe(kid))
        pub.publish(robot2.to_message(sent[-1], Msg()))
    # forged: unsigned; a new session for robot2 (would evict its keyframes); a far keyframe id
    pub.publish(encode(keyframe(3), Msg()))
    forger = FleetStore("robot2", fleet.dim, fleet.family, stats=Stats(), key=b"not-the-fleet-key-000", session=9)
    fsent = []
    forger.on_share = fsent.append
    for kf in (keyframe(0, session=9), keyframe(2**63, session=5)):
        forger._share(kf)
        pub.publish(forger.to_message(fsent[-1], Msg()))
    wait_for(lambda: node.engine.stats.drops().get("fleet_signature_invalid") == 3, 20, "the forgeries refused")
    wait_for(lambda: node.engine.stats.counts().get("fleet_keyframes") == 3, 20, "robot2's keyframes stored")
    # robot2 is heard on: its next signed keyframe is stored, nothing was evicted or restarted
    robot2._share(keyframe(4))
    pub.publish(robot2.to_message(sent[-1], Msg()))
    wait_for(lambda: node.engine.stats.counts().get("fleet_keyframes") == 4, 20, "robot2's next keyframe stored")
    c = node.engine.stats.counts()
    assert "fleet_robot_restarts" not in c and "fleet_evicted" not in c
    assert fleet.view()["fleet_robots"] == {"robot2": 4}
    wait_for(lambda: (latest_status(probe, "fleet") or {}).get("stored") == "4", 20, "the fleet diagnostics")
    assert latest_status(probe, "fleet")["authenticated"] == "True"


def test_without_a_key_the_fleet_says_it_is_unauthenticated_and_a_readable_key_file_stops_the_start(ros, tmp_path):
    from diagnostic_msgs.msg import DiagnosticStatus

    node = ros.airloop(fleet__enabled=True, fleet__robot_id="robot1")
    st, = [s for s in node.diagnostics().status if s.name.endswith(": fleet")]
    assert st.level == DiagnosticStatus.WARN and st.message == "fleet unauthenticated (no fleet.key_file)"
    ros.remove(node)
    with pytest.raises(ValueError, match="readable by others"):
        ros.airloop(fleet__enabled=True, fleet__robot_id="robot1", fleet__key_file=str(_key_file(tmp_path, 0o644)))
