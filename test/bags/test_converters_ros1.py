"""ROS 1 -> ROS 2 conversion of the real T265 bag: images and odometry survive intact."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from bags_tools import typestore as ts
from bags_tools.converters import ros1
from bags_tools.frames import read_frames, write_bag
from bags_tools.records import TOPIC_ENVIRONMENT

IMG = "/camera/fisheye1/image_raw"
ODOM = "/camera/odom/sample"


@pytest.fixture(scope="module")
def t265(shared_data):
    bag = shared_data / "t265" / "trimmed_locoffice.bag"
    ref = {}
    with AnyReader([bag]) as r:
        for c, t, raw in r.messages():
            if c.topic in (IMG, ODOM, "/camera/fisheye2/image_raw"):
                ref.setdefault(c.topic, []).append((t, r.deserialize(raw, c.msgtype)))
    return bag, ref


def test_t265_messages_copied_through(t265, tmp_path):
    bag, ref = t265
    out = tmp_path / "t265"
    counts = ros1.convert_bag(bag, out, env="locoffice")
    assert counts == {TOPIC_ENVIRONMENT: 1, ODOM: 19, IMG: 3, "/camera/fisheye2/image_raw": 3}
    got = {}
    with open(out / "t265.mcap", "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            got.setdefault(channel.topic, []).append(
                (message.log_time, schema.name, ts.jazzy().deserialize_cdr(message.data, schema.name)))
    assert [m.data for _, _, m in got[TOPIC_ENVIRONMENT]] == ["locoffice"]
    for topic in (IMG, "/camera/fisheye2/image_raw"):
        assert len(got[topic]) == len(ref[topic]) == 3
        for (t1, m1), (t2, schema, m2) in zip(ref[topic], got[topic]):
            assert t1 == t2 and schema == "sensor_msgs/msg/Image"
            assert m1.header.stamp.sec == m2.header.stamp.sec and m1.header.stamp.nanosec == m2.header.stamp.nanosec
            assert m1.header.frame_id == m2.header.frame_id
            assert (m2.encoding, m2.height, m2.width, m2.step) == ("mono8", m1.height, m1.width, m1.step)
            assert m1.encoding == "mono8"
            assert np.array_equal(np.asarray(m1.data), np.asarray(m2.data))
    assert len(got[ODOM]) == 19
    for (t1, m1), (t2, schema, m2) in zip(ref[ODOM], got[ODOM]):
        assert t1 == t2 and schema == "nav_msgs/msg/Odometry"
        assert ts.time_ns(m1.header.stamp) == ts.time_ns(m2.header.stamp)
        assert (m1.header.frame_id, m1.child_frame_id) == (m2.header.frame_id, m2.child_frame_id)
        assert np.array_equal(ts.pose_from_msg(m1.pose.pose), ts.pose_from_msg(m2.pose.pose))
        assert np.array_equal(m1.pose.covariance, m2.pose.covariance)
        assert np.array_equal(m1.twist.covariance, m2.twist.covariance)
        for a in ("linear", "angular"):
            v1, v2 = getattr(m1.twist.twist, a), getattr(m2.twist.twist, a)
            assert (v1.x, v1.y, v1.z) == (v2.x, v2.y, v2.z)
    # read back through frames.read_frames: env applies to the first frame even though its header
    # stamp precedes the bag's first log time
    frames = list(read_frames(out, image_topic=IMG, odom_topic=ODOM))
    assert [f.env for f in frames] == ["locoffice"] * 3
    assert all(f.image.shape == (800, 848) for f in frames)


def test_t265_topic_selection_and_records(t265, tmp_path):
    bag, ref = t265
    counts = ros1.convert_bag(bag, tmp_path / "o", topics=[ODOM])
    assert counts == {TOPIC_ENVIRONMENT: 1, ODOM: 19}
    with pytest.raises(KeyError, match="not in ROS 1 bag"):
        ros1.convert_bag(bag, tmp_path / "x", topics=["/nope"])
    assert not (tmp_path / "x").exists()
    with pytest.raises(KeyError, match="choose an image topic"):
        ros1.iter_records(bag)
    recs = list(ros1.iter_records(bag, image_topic=IMG))
    assert [r.index for r in recs] == [0, 1, 2]
    for r, (_, m) in zip(recs, ref[IMG]):
        assert r.stamp == ts.time_ns(m.header.stamp) / 1e9
        assert np.array_equal(r.image, np.asarray(m.data).reshape(800, 848))
    # odometry at 200 Hz brackets images 1, 2; image 0 precedes the first odometry sample
    odo_t = np.array([ts.time_ns(m.header.stamp) for _, m in ref[ODOM]])
    assert recs[0].pose is None
    for r in recs[1:]:
        ns = round(r.stamp * 1e9)
        k = int(np.searchsorted(odo_t, ns)) - 1
        p0, p1 = (ts.pose_from_msg(ref[ODOM][j][1].pose.pose) for j in (k, k + 1))
        u = (ns - odo_t[k]) / (odo_t[k + 1] - odo_t[k])
        np.testing.assert_allclose(r.pose[:3], (1 - u) * p0[:3] + u * p1[:3], atol=1e-6)
    # the records go through write_bag too (mono8 kept)
    write_bag(recs, tmp_path / "r")
    back = list(read_frames(tmp_path / "r"))
    assert all(np.array_equal(a.image, b.image) for a, b in zip(recs, back))


def test_not_a_ros1_bag(tmp_path):
    f = tmp_path / "broken.bag"
    f.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)
    with pytest.raises(ValueError, match="cannot read ROS 1 bag"):
        ros1.convert_bag(f, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(FileNotFoundError, match="missing ROS 1 bag"):
        ros1.convert_bag(tmp_path / "none.bag", tmp_path / "out")


def test_a_type_whose_ros1_fields_differ_from_jazzy_is_refused_not_migrated():
    from types import SimpleNamespace

    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    same = get_typestore(Stores.ROS1_NOETIC)
    raw = same.serialize_ros1(same.types["std_msgs/msg/String"](data="hello"), "std_msgs/msg/String")
    cdr = ros1.cdr_converter(SimpleNamespace(typestore=same), "std_msgs/msg/String")(raw)
    assert ts.jazzy().deserialize_cdr(cdr, "std_msgs/msg/String").data == "hello"
    other = get_typestore(Stores.EMPTY)
    other.register(get_types_from_msg("int32 data", "std_msgs/msg/String"))
    with pytest.raises(ValueError, match="other fields than the Jazzy type"):
        ros1.cdr_converter(SimpleNamespace(typestore=other), "std_msgs/msg/String")
    with pytest.raises(KeyError, match="not a ROS 2 Jazzy type"):
        ros1.cdr_converter(SimpleNamespace(typestore=other), "my_pkg/msg/Thing")
