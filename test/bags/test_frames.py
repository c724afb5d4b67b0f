"""bags_tools.frames: write_bag / read_frames, checked against mcap's own reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from bags_tools import typestore as ts
from bags_tools.bag_reader import open_reader
from bags_tools.bag_writer import BagWriter
from bags_tools.frames import read_frames, write_bag
from bags_tools.records import (
    TOPIC_CAMERA_INFO,
    TOPIC_DEPTH,
    TOPIC_ENVIRONMENT,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMAGE,
    TOPIC_IMAGE_COMPRESSED,
    TOPIC_ODOM,
    FrameRecord,
)

K = np.array([[40.0, 0.0, 31.5], [0.0, 41.0, 15.5], [0.0, 0.0, 1.0]])


def make_records(n=6, h=32, w=64, seed=0, mono=False, depth=True, envs=("spring", "winter")):
    rng = np.random.default_rng(seed)
    recs = []
    for i in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        shape = (h, w) if mono else (h, w, 3)
        recs.append(FrameRecord(
            stamp=100.0 + 0.1 * i,
            env=envs[0] if i < n // 2 else envs[1],
            image=rng.integers(0, 256, shape, dtype=np.uint8),
            index=i if i < n // 2 else i - n // 2,
            pose=np.r_[rng.normal(size=3) * 10, q],
            depth=rng.uniform(0.5, 20, (h, w)).astype(np.float32) if depth else None,
            K=K.copy(),
        ))
    return recs


def mcap_messages(bag: Path):
    """(topic, schema name, log_time, decoded msg) read by the mcap library alone."""
    files = list(bag.glob("*.mcap"))
    assert len(files) == 1
    out = []
    with open(files[0], "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            out.append((channel.topic, schema.name, message.log_time,
                        ts.jazzy().deserialize_cdr(message.data, schema.name)))
    return out, summary


def test_roundtrip_rosbags_and_mcap(tmp_path):
    recs = make_records()
    out = tmp_path / "bag"
    counts = write_bag(recs, out)
    assert counts == {TOPIC_ENVIRONMENT: 2, TOPIC_CAMERA_INFO: 6, TOPIC_IMAGE: 6, TOPIC_DEPTH: 6,
                      TOPIC_ODOM: 6, TOPIC_GROUND_TRUTH: 6}
    # Only the finished bag is left: no temporary sibling.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["bag.mcap"]
    assert meta["message_count"] == 32

    # rosbags path
    back = list(read_frames(out))
    assert len(back) == len(recs)
    for a, b in zip(recs, back):
        assert b.stamp == a.stamp and b.env == a.env and b.index == a.index
        assert b.image.dtype == np.uint8 and np.array_equal(b.image, a.image)
        assert b.depth.dtype == np.float32 and np.array_equal(b.depth, a.depth)
        assert np.array_equal(b.pose, a.pose)
        assert np.array_equal(b.K, a.K)
        assert b.extra == {}

    # mcap path: counts, topics, schema names and stamps from mcap's own reader
    msgs, summary = mcap_messages(out)
    schema_of = {t: s for t, s, _, _ in msgs}
    assert schema_of == {TOPIC_ENVIRONMENT: "std_msgs/msg/String", TOPIC_CAMERA_INFO: "sensor_msgs/msg/CameraInfo",
                         TOPIC_IMAGE: "sensor_msgs/msg/Image", TOPIC_DEPTH: "sensor_msgs/msg/Image",
                         TOPIC_ODOM: "nav_msgs/msg/Odometry", TOPIC_GROUND_TRUTH: "geometry_msgs/msg/PoseStamped"}
    by_topic = {}
    for t, _, log, m in msgs:
        by_topic.setdefault(t, []).append((log, m))
    assert {t: len(v) for t, v in by_topic.items()} == counts
    chan_counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert chan_counts == counts
    want_ns = [100_000_000_000 + 100_000_000 * i for i in range(6)]
    for topic in (TOPIC_IMAGE, TOPIC_DEPTH, TOPIC_ODOM, TOPIC_GROUND_TRUTH, TOPIC_CAMERA_INFO):
        assert [log for log, _ in by_topic[topic]] == want_ns
        assert [ts.time_ns(m.header.stamp) for _, m in by_topic[topic]] == want_ns
    assert [(log, m.data) for log, m in by_topic[TOPIC_ENVIRONMENT]] == [(want_ns[0], "spring"), (want_ns[3], "winter")]
    for rec, (_, m) in zip(recs, by_topic[TOPIC_IMAGE]):
        assert (m.encoding, m.height, m.width, m.step) == ("rgb8", 32, 64, 64 * 3)
        assert np.array_equal(np.asarray(m.data).reshape(32, 64, 3), rec.image)
    for rec, (_, m) in zip(recs, by_topic[TOPIC_DEPTH]):
        assert m.encoding == "32FC1" and m.step == 64 * 4 and m.is_bigendian == 0
        assert np.array_equal(np.frombuffer(np.asarray(m.data).tobytes(), "<f4").reshape(32, 64), rec.depth)
    for rec, (_, m) in zip(recs, by_topic[TOPIC_ODOM]):
        p, q = m.pose.pose.position, m.pose.pose.orientation
        assert [p.x, p.y, p.z, q.x, q.y, q.z, q.w] == rec.pose.tolist()
        assert m.header.frame_id == "odom" and m.child_frame_id == "camera"
    for rec, (_, m) in zip(recs, by_topic[TOPIC_GROUND_TRUTH]):
        p, q = m.pose.position, m.pose.orientation
        assert [p.x, p.y, p.z, q.x, q.y, q.z, q.w] == rec.pose.tolist()
    _, info = by_topic[TOPIC_CAMERA_INFO][0]
    assert np.array_equal(np.asarray(info.k).reshape(3, 3), K)
    assert np.array_equal(np.asarray(info.p).reshape(3, 4)[:, :3], K) and (info.width, info.height) == (64, 32)


def test_compressed_png_is_lossless_and_mono_stays_mono(tmp_path):
    recs = make_records(n=4, mono=True, depth=False, envs=("a", "a"))
    counts = write_bag(recs, tmp_path / "c", compressed="png")
    assert TOPIC_IMAGE_COMPRESSED in counts and TOPIC_IMAGE not in counts
    back = list(read_frames(tmp_path / "c"))
    assert [r.image.shape for r in back] == [(32, 64)] * 4
    assert all(np.array_equal(a.image, b.image) for a, b in zip(recs, back))
    msgs, _ = mcap_messages(tmp_path / "c")
    fmts = {m.format for t, _, _, m in msgs if t == TOPIC_IMAGE_COMPRESSED}
    assert fmts == {"mono8; png compressed mono8"}
    # raw mono8 too
    write_bag(recs, tmp_path / "r")
    msgs, _ = mcap_messages(tmp_path / "r")
    assert {m.encoding for t, _, _, m in msgs if t == TOPIC_IMAGE} == {"mono8"}


def test_jpeg_and_rgb_png(tmp_path):
    # A smooth image so JPEG error is small and colour order is checkable.
    img = np.zeros((32, 64, 3), np.uint8)
    img[..., 0] = 200  # red
    img[..., 2] = 30
    recs = [FrameRecord(stamp=1.0 + i, env="e", image=img, index=i) for i in range(2)]
    write_bag(recs, tmp_path / "j", compressed="jpeg")
    write_bag(recs, tmp_path / "p", compressed=True)
    j = next(read_frames(tmp_path / "j"))
    p = next(read_frames(tmp_path / "p"))
    assert np.array_equal(p.image, img)
    assert np.abs(j.image.astype(int) - img).max() <= 3


def test_odom_pose_extra_is_written_to_odom_only(tmp_path):
    recs = make_records(n=2, depth=False)
    drift = recs[0].pose.copy()
    drift[0] += 1.5
    recs[0].extra["odom_pose"] = drift
    write_bag(recs, tmp_path / "b")
    back = list(read_frames(tmp_path / "b"))
    assert np.array_equal(back[0].pose, recs[0].pose)
    assert np.array_equal(back[0].extra["odom_pose"], drift)
    assert "odom_pose" not in back[1].extra
    odom = list(read_frames(tmp_path / "b", pose_source="odom"))
    assert np.array_equal(odom[0].pose, drift)


def test_topics_override_and_disable(tmp_path):
    recs = make_records(n=2)
    counts = write_bag(recs, tmp_path / "b", topics={"image": "/cam/img", "depth": None, "odom": None})
    assert set(counts) == {TOPIC_ENVIRONMENT, TOPIC_CAMERA_INFO, "/cam/img", TOPIC_GROUND_TRUTH}
    back = list(read_frames(tmp_path / "b"))
    assert back[0].depth is None and np.array_equal(back[0].image, recs[0].image)
    with pytest.raises(KeyError, match="unknown topic keys"):
        write_bag(recs, tmp_path / "x", topics={"imagee": "/a"})


def test_read_frames_limit_and_interpolation(tmp_path):
    # Poses only on every other frame (pose None) -> interpolation fills the gap.
    recs = make_records(n=5, depth=False, envs=("a", "a"))
    recs[0].pose = np.array([0.0, 0, 0, 0, 0, 0, 1])
    recs[2].pose = np.array([2.0, 4.0, 0, 0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    recs[1].pose = None
    write_bag(recs, tmp_path / "b")
    back = list(read_frames(tmp_path / "b"))
    assert back[1].pose is None
    interp = list(read_frames(tmp_path / "b", interpolate=True, limit=2))
    assert len(interp) == 2
    # halfway in time: position midpoint, yaw 45 deg (half of 90)
    np.testing.assert_allclose(interp[1].pose[:3], [1.0, 2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(interp[1].pose[3:], [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)], atol=1e-9)


def test_refuses_existing_output_and_overwrites_bag_only(tmp_path):
    recs = make_records(n=2)
    out = tmp_path / "b"
    write_bag(recs, out)
    before = (out / "b.mcap").read_bytes()
    with pytest.raises(FileExistsError, match="already exists"):
        write_bag(recs, out)
    assert (out / "b.mcap").read_bytes() == before
    other = make_records(n=4, seed=3)
    write_bag(other, out, overwrite=True)
    assert len(list(read_frames(out))) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]
    notbag = tmp_path / "docs"
    notbag.mkdir()
    (notbag / "thesis.tex").write_text("precious")
    with pytest.raises(FileExistsError, match="not a rosbag2 folder"):
        write_bag(recs, notbag, overwrite=True)
    assert (notbag / "thesis.tex").read_text() == "precious"


def test_failure_mid_stream_leaves_nothing(tmp_path):
    recs = make_records(n=4)
    recs[3].image = np.zeros((10, 10, 3), np.uint8)
    with pytest.raises(ValueError, match="mixed image sizes"):
        write_bag(recs, tmp_path / "b")
    assert list(tmp_path.iterdir()) == []

    def boom():
        yield from make_records(n=2)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_bag(boom(), tmp_path / "b")
    assert list(tmp_path.iterdir()) == []
    # failure during an overwrite keeps the old bag
    write_bag(make_records(n=2), tmp_path / "b")
    with pytest.raises(ValueError):
        write_bag(recs, tmp_path / "b", overwrite=True)
    assert len(list(read_frames(tmp_path / "b"))) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda r: setattr(r[1], "stamp", r[0].stamp), "strictly increase"),
        (lambda r: setattr(r[1], "stamp", float("nan")), "finite"),
        (lambda r: setattr(r[1], "pose", np.array([0, 0, np.nan, 0, 0, 0, 1.0])), "NaN"),
        (lambda r: setattr(r[1], "pose", np.zeros(7)), "quaternion"),
        (lambda r: setattr(r[1], "pose", np.zeros(6)), r"shape \(7,\)"),
        (lambda r: setattr(r[1], "depth", np.zeros((3, 3), np.float32)), "depth has shape"),
        (lambda r: setattr(r[1], "image", np.zeros((32, 64, 3), np.float32)), "uint8"),
        (lambda r: setattr(r[1], "K", np.eye(2)), "3x3"),
    ],
)
def test_bad_records_are_refused_naming_the_record(tmp_path, mutate, message):
    recs = make_records(n=3)
    mutate(recs)
    with pytest.raises(ValueError, match=message) as ei:
        write_bag(recs, tmp_path / "b")
    assert "record 1" in str(ei.value)
    assert list(tmp_path.iterdir()) == []


def test_empty_input_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        write_bag([], tmp_path / "b")
    assert list(tmp_path.iterdir()) == []


def test_unnormalised_quaternion_is_normalised(tmp_path):
    recs = make_records(n=1, depth=False)
    recs[0].pose = np.array([1.0, 2, 3, 0, 0, 0, 2.0])
    write_bag(recs, tmp_path / "b")
    assert np.array_equal(next(read_frames(tmp_path / "b")).pose, [1, 2, 3, 0, 0, 0, 1])


def test_bag_writer_raw_messages(tmp_path):
    with BagWriter(tmp_path / "w") as w:
        w.write("/chatter", ts.STRING, 5, ts.string_msg("hi"))
        with pytest.raises(ValueError, match="already carries"):
            w.write("/chatter", ts.ODOMETRY, 6, None)
    with open_reader(tmp_path / "w") as (conns, messages):
        assert [(c.topic, c.msgtype) for c in conns] == [("/chatter", ts.STRING)]
        got = [(c.topic, t) for c, t, _ in messages]
    assert got == [("/chatter", 5)]


def test_odometry_covariance_and_twist_reach_the_bag(tmp_path):
    """The synthetic world's odometry covariance/twist are on /odom as the records carry them
    (read by mcap's own reader) and come back in read_frames; records without them get zeros."""
    from bags_tools.synth import world

    recs = list(world.generate(3, ["city"], 6))
    plain = make_records(n=2, depth=False)
    plain = [FrameRecord(stamp=recs[-1].stamp + 1.0 + r.stamp, env="plain", image=recs[0].image, index=i, pose=r.pose)
             for i, r in enumerate(plain)]
    write_bag(recs + plain, tmp_path / "b")
    msgs, _ = mcap_messages(tmp_path / "b")
    odom = [m for topic, _, _, m in msgs if topic == TOPIC_ODOM]
    assert len(odom) == len(recs) + len(plain)
    for rec, m in zip(recs, odom):
        cov = np.asarray(m.pose.covariance).reshape(6, 6)
        np.testing.assert_array_equal(cov, rec.extra["odom_pose_covariance"])
        np.testing.assert_array_equal(np.asarray(m.twist.covariance).reshape(6, 6),
                                      rec.extra["odom_twist_covariance"])
        t = m.twist.twist
        np.testing.assert_array_equal([t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z],
                                      rec.extra["odom_twist"])
    assert np.any(np.asarray(odom[len(recs) - 1].pose.covariance))  # drift accumulated: a real covariance
    for m in odom[len(recs):]:
        assert not np.any(np.asarray(m.pose.covariance)) and not np.any(np.asarray(m.twist.covariance))
    back = list(read_frames(tmp_path / "b"))
    for rec, b in zip(recs, back):
        for key in ("odom_pose_covariance", "odom_twist", "odom_twist_covariance"):
            if np.any(rec.extra[key]):
                np.testing.assert_array_equal(b.extra[key], rec.extra[key])
            else:
                assert key not in b.extra  # all zero reads as unknown
    assert all(k not in b.extra for b in back[len(recs):] for k in ("odom_pose_covariance", "odom_twist"))


def test_bad_odometry_covariance_is_refused_naming_it(tmp_path):
    recs = make_records(n=2, depth=False)
    recs[1].extra["odom_pose_covariance"] = np.full((6, 6), np.nan)
    with pytest.raises(ValueError, match=r"record 1 .*odometry pose covariance"):
        write_bag(recs, tmp_path / "b")
    recs[1].extra["odom_pose_covariance"] = np.eye(5)
    with pytest.raises(ValueError, match=r"record 1 .*odometry pose covariance must be 36"):
        write_bag(recs, tmp_path / "c")
