"""msg_defs/tf2_msgs (built by tools/setup_env.sh) is wire-compatible with ROS 2 Jazzy's tf2_msgs.

DDS endpoints only match when the type hashes agree, so a TFMessage whose hash differs from the
real one would never reach rviz, tf2 listeners or rosbag2 of a real ROS install.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

# The RIHS01 hash of tf2_msgs/msg/TFMessage in ROS 2 Jazzy (rosdistro's tf2_msgs; rosbags' Jazzy
# typestore computes the same). Written out, not computed, so a regression cannot move both sides.
JAZZY_TFMESSAGE_RIHS01 = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"


def test_installed_type_description_has_the_jazzy_hash():
    tf2_msgs = pytest.importorskip("tf2_msgs", reason="tf2_msgs is not built/installed (tools/setup_env.sh)")
    # An ament prefix install: <prefix>/share/tf2_msgs/msg/TFMessage.json beside lib/python3.11/site-packages.
    prefix = Path(tf2_msgs.__file__).resolve().parents[4]
    desc = prefix / "share" / "tf2_msgs" / "msg" / "TFMessage.json"
    if not desc.exists():
        desc = Path(sys.prefix) / "share" / "tf2_msgs" / "msg" / "TFMessage.json"
    assert desc.exists(), f"no installed type description for tf2_msgs/msg/TFMessage near {prefix}"
    hashes = {h["type_name"]: h["hash_string"] for h in json.loads(desc.read_text())["type_hashes"]}
    assert hashes["tf2_msgs/msg/TFMessage"] == JAZZY_TFMESSAGE_RIHS01


def test_type_support_announces_the_jazzy_hash_on_dds():
    pytest.importorskip("rclpy")
    pytest.importorskip("tf2_msgs", reason="tf2_msgs is not built/installed (tools/setup_env.sh)")
    import rclpy
    from tf2_msgs.msg import TFMessage

    # The hash DDS discovery carries comes from the compiled type support, not from the JSON file.
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("airloop_tf2_msgs_hash", context=context)
        node.create_publisher(TFMessage, "/airloop_test/tf_hash", 10)
        infos = node.get_publishers_info_by_topic("/airloop_test/tf_hash")
        assert len(infos) == 1
        assert infos[0].topic_type == "tf2_msgs/msg/TFMessage"
        assert str(infos[0].topic_type_hash) == JAZZY_TFMESSAGE_RIHS01
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_fields_are_transform_stamped_sequence():
    pytest.importorskip("tf2_msgs", reason="tf2_msgs is not built/installed (tools/setup_env.sh)")
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    assert TFMessage.get_fields_and_field_types() == {"transforms": "sequence<geometry_msgs/TransformStamped>"}
    msg = TFMessage(transforms=[TransformStamped(child_frame_id="odom")])
    assert msg.transforms[0].child_frame_id == "odom"


def test_literal_agrees_with_rosbags_jazzy_typestore():
    # A second, independent source for the literal above (rosbags hashes its own Jazzy definitions).
    typesys = pytest.importorskip("rosbags.typesys")
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    assert store.hash_rihs01("tf2_msgs/msg/TFMessage") == JAZZY_TFMESSAGE_RIHS01
