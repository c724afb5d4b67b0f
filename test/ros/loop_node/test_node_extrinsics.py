"""Camera extrinsics from tf in the node over real DDS: a latched /tf_static published before the node
starts reaches it and the verifier uses it; the diagnostics say where the extrinsics came from and WARN
when the parameter disagrees with tf, or when neither gives them and the frame names differ."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")
pytest.importorskip("tf2_msgs", reason="tf2_msgs is not built/installed")

from geometry_msgs.msg import TransformStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from tf2_msgs.msg import TFMessage  # noqa: E402

from airloop_ros.ros.qos import TF_QOS, TF_STATIC_QOS  # noqa: E402
from airloop_ros.testing import latest_status, wait_for  # noqa: E402
from airloop_ros.testing.synthetic import place_image  # noqa: E402
from bags_tools.synth.mounting import BASE_FRAME, MOUNT, OPTICAL_FRAME  # noqa: E402

T0 = 1_700_000_000 * 10**9
DEFAULT_B = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _tf_message(edges):
    msg = TFMessage()
    for parent, child, p in edges:
        t = TransformStamped()
        t.header.frame_id, t.child_frame_id = parent, child
        tr, q = t.transform.translation, t.transform.rotation
        tr.x, tr.y, tr.z = (float(v) for v in p[:3])
        q.x, q.y, q.z, q.w = (float(v) for v in p[3:])
        msg.transforms.append(t)
    return msg


def _frames(probe, node, n=3):
    """Odometry of base_link and images stamped with the optical frame (what a robot's drivers send)."""
    wait_for(lambda: probe.pub_image.get_subscription_count() > 0 and probe.pub_odom.get_subscription_count() > 0,
             20, "the node's image and odometry subscriptions")
    for k in range(n):
        m = Odometry()
        m.header.stamp = probe.stamp(T0 + k * 10**8)
        m.header.frame_id, m.child_frame_id = "odom", BASE_FRAME
        m.pose.pose.position.x = 0.1 * k
        m.pose.pose.orientation.w = 1.0
        probe.pub_odom.publish(m)
        probe.image(T0 + k * 10**8, place_image(k, 0, (60, 80)), frame_id=OPTICAL_FRAME)
    wait_for(lambda: node.engine.stats.counts().get("images", 0) >= n, 20, "the images taken")


def _status(probe, pred, what):
    wait_for(lambda: (s := latest_status(probe, "verification")) is not None and pred(s), 30, what)
    return latest_status(probe, "verification")


def test_a_latched_tf_static_published_before_the_node_gives_the_verifier_the_mount(ros):
    probe = ros.probe()
    pub = probe.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
    pub.publish(_tf_message(MOUNT.static_transforms()))   # once, before the node exists: tf2's static broadcaster
    node = ros.airloop(verification__enabled=True)
    _frames(probe, node)
    s = _status(probe, lambda s: s.get("extrinsics_source") == "tf", "extrinsics from tf")
    assert s["extrinsics_body_frame"] == BASE_FRAME and s["extrinsics_camera_frame"] == OPTICAL_FRAME
    assert s["extrinsics_body_T_camera"].startswith("[0.3 0.1 1.2 ") and s["extrinsics_tf_static"] == "True"
    assert s["tf_frames"] == "3" and s["extrinsics_parameter_set"] == "False"
    assert s["_level"] == 0 and s["_message"] == "ok"
    np.testing.assert_allclose(node.engine.verifier.body_T_camera(), MOUNT.body_T_camera, atol=1e-9)


def test_a_parameter_that_disagrees_with_tf_warns_and_tf_is_used(ros):
    probe = ros.probe()
    pub = probe.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
    pub.publish(_tf_message(MOUNT.static_transforms()))
    # set by hand: the height, but neither the 0.3 m offset nor the 10 degree turn
    node = ros.airloop(verification__enabled=True,
                       verification__body_T_camera=[0.0, 0.0, 1.2, -0.5, 0.5, -0.5, 0.5])
    _frames(probe, node)
    s = _status(probe, lambda s: s["_level"] == 1, "the disagreement WARN")
    assert f"tf {BASE_FRAME} <- {OPTICAL_FRAME}" in s["_message"] and "verification.body_T_camera" in s["_message"]
    assert "differ by 0.316 m and 10.0 deg; using tf" in s["_message"]
    assert s["extrinsics_source"] == "tf" and s["extrinsics_parameter_set"] == "True"
    np.testing.assert_allclose(node.engine.verifier.body_T_camera(), MOUNT.body_T_camera, atol=1e-9)


def test_by_default_the_mount_comes_from_tf_static_only(ros):
    """/tf carries every moving frame of a robot (the backend's map -> odom at 20 Hz too): not read
    unless extrinsics.dynamic_tf is set."""
    node = ros.airloop(verification__enabled=True)
    other = ros.airloop("airloop_dynamic", verification__enabled=True, extrinsics__dynamic_tf=True)
    # the node's own entities: in its graph as soon as they exist
    assert node.count_subscribers("/tf_static") >= 1
    assert [i.node_name for i in node.get_subscriptions_info_by_topic("/tf")].count(node.get_name()) == 0
    assert [i.node_name for i in other.get_subscriptions_info_by_topic("/tf")].count(other.get_name()) == 1


def test_without_tf_different_frame_names_warn_until_a_transform_arrives_on_tf(ros):
    probe = ros.probe()
    node = ros.airloop(verification__enabled=True, extrinsics__dynamic_tf=True)
    _frames(probe, node)
    s = _status(probe, lambda s: s["_level"] == 1, "the unknown-extrinsics WARN")
    assert f"'{BASE_FRAME}'" in s["_message"] and f"'{OPTICAL_FRAME}'" in s["_message"]
    assert "verification.body_T_camera is its default" in s["_message"] and s["extrinsics_source"] == "parameter"
    np.testing.assert_array_equal(node.engine.verifier.body_T_camera(), DEFAULT_B)
    # the mount on /tf (a robot_state_publisher's, volatile): taken, the WARN goes
    pub = probe.create_publisher(TFMessage, "/tf", TF_QOS)
    wait_for(lambda: pub.get_subscription_count() > 0, 20, "the node's /tf subscription")
    pub.publish(_tf_message(MOUNT.static_transforms()))
    s = _status(probe, lambda s: s.get("extrinsics_source") == "tf", "extrinsics from /tf")
    assert s["extrinsics_tf_static"] == "False"
    s = _status(probe, lambda s: s["_level"] == 0, "the WARN gone")
    np.testing.assert_allclose(node.engine.verifier.body_T_camera(), MOUNT.body_T_camera, atol=1e-9)


def _replay_city(ros, tmp_path, **params):
    """The synthetic city bag (its /tf_static and all) played into a verifying node; its candidates and the
    ground truth (base_link) by stamp."""
    from airloop_ros.replay.bag_replay import PLAY_TOPICS, render_bag
    from airloop_ros.testing import play_bag
    from airloop_ros.testing.sensors import verifying_params

    bag = tmp_path / "bag"
    gt, _ = render_bag(bag, seed=7, envs=["city"], frames_per_env=90, odom_noise=0.0)
    node = ros.airloop(**verifying_params(**params))
    probe = ros.probe()
    play_bag(bag, PLAY_TOPICS)
    eng = node.engine
    wait_for(lambda: eng.stats.counts().get("images", 0) >= 85 and eng.stats.counts().get("frames_processed", 0)
             == eng.stats.counts().get("images", 0) and eng.verifier.pending() == 0, 120, "the replay processed")
    n = eng.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == n, 20, "the candidates delivered")
    return node, probe, gt


def test_a_replayed_synthetic_bag_verifies_loops_at_base_links_pose_through_its_tf_static(ros, tmp_path):
    from airloop_core.geometry import pose_error, relative_pose
    from airloop_ros.settings import defaults

    # the parameter at its default: only the bag's /tf_static can tell the node where the camera is
    node, probe, gt = _replay_city(ros, tmp_path, verification__body_T_camera=defaults()["verification.body_T_camera"])
    s = _status(probe, lambda s: s.get("extrinsics_source") == "tf", "extrinsics from the bag's /tf_static")
    assert s["_level"] == 0 and s["extrinsics_body_frame"] == BASE_FRAME
    assert s["extrinsics_camera_frame"] == OPTICAL_FRAME
    np.testing.assert_allclose(node.engine.verifier.body_T_camera(), MOUNT.body_T_camera, atol=1e-9)
    errors = []
    for c in probe.got(probe.candidates):
        assert c.verified
        assert c.header.frame_id == BASE_FRAME   # the pose is between base_link poses: named so
        q, m = (x.sec * 10**9 + x.nanosec for x in (c.query_stamp, c.match_stamp))
        p, o = c.relative_pose_match_query.position, c.relative_pose_match_query.orientation
        errors.append(pose_error([p.x, p.y, p.z, o.x, o.y, o.z, o.w], relative_pose(gt[m][1], gt[q][1]))[0])
    # the 90-frame replay closes about 5 loops; a loaded machine may lose a frame or two before the node
    assert len(errors) >= 3, errors
    # these loops span metres: the mount's turn and lever arm, left out (the default), put decimetres into them
    assert np.median(errors) < 0.2, errors
