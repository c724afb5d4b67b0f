"""The bag player, as a subprocess, into real rclpy subscribers of this test process."""

from __future__ import annotations

import argparse
import os
import random
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from bags_tools import play  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
NS = "/airloop_play_test"
TA, TB = f"{NS}/a", f"{NS}/b"
T0 = 100_000_000_000  # bag start, ns
A_TIMES = [T0 + k * 100_000_000 for k in range(10)]  # 0.0 .. 0.9 s
B_TIMES = [T0 + 50_000_000 + k * 200_000_000 for k in range(5)]  # 0.05 .. 0.85 s
DEADLINE_S = 60.0  # hang guard only; nothing asserts on elapsed time


def _write_bag(path: Path) -> dict:
    """A small MCAP bag written with rosbags directly; returns topic -> [(ns, cdr bytes)]."""
    store = get_typestore(Stores.ROS2_JAZZY)
    Str, Img = store.types["std_msgs/msg/String"], store.types["sensor_msgs/msg/Image"]
    Hdr, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    import numpy as np

    out = {TA: [], TB: []}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        ca = w.add_connection(TA, "std_msgs/msg/String", typestore=store)
        cb = w.add_connection(TB, "sensor_msgs/msg/Image", typestore=store)
        items = [(t, TA, Str(data=f"a{k}")) for k, t in enumerate(A_TIMES)]
        for k, t in enumerate(B_TIMES):
            hdr = Hdr(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="cam")
            items.append((t, TB, Img(header=hdr, height=2, width=2, encoding="rgb8", is_bigendian=0, step=6,
                                     data=np.full(12, k, np.uint8))))
        for t, topic, msg in sorted(items, key=lambda x: x[0]):
            raw = store.serialize_cdr(msg, "std_msgs/msg/String" if topic == TA else "sensor_msgs/msg/Image")
            w.write(ca if topic == TA else cb, t, raw)
            out[topic].append((t, bytes(raw)))
    return out


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("play") / "bag"
    return path, _write_bag(path)


@pytest.fixture(scope="module")
def ros():
    domain = random.randint(1, 200)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    yield ctx, domain
    rclpy.shutdown(context=ctx)


def _player_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "bags_tools", "play", *map(str, args)]


def _play_into(ros, args, data_topics, until, stop_when_done=False):
    """Start the player, collect raw data + /clock until ``until(got)`` and the player exits."""
    ctx, domain = ros
    node = rclpy.create_node(f"play_test_{uuid.uuid4().hex[:8]}", context=ctx)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    got = {t: [] for t in data_topics}
    got["/clock"] = []
    for topic, cls in data_topics.items():
        node.create_subscription(cls, topic, lambda m, t=topic: got[t].append(bytes(m)), qos, raw=True)
    node.create_subscription(Clock, "/clock", lambda m: got["/clock"].append(
        m.clock.sec * 10**9 + m.clock.nanosec), qos)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    proc = subprocess.Popen(_player_cmd(*args), cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + DEADLINE_S
        stopped = False
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
            done = until(got)
            if done and stop_when_done and not stopped:
                proc.terminate()  # once: the player treats SIGTERM as "stop now, cleanly"
                stopped = True
            if done and proc.poll() is not None:
                break
        for _ in range(5):  # drain whatever is still queued
            ex.spin_once(timeout_sec=0.05)
        rc = proc.wait(timeout=20)
        out, err = proc.communicate(timeout=5)
        if not until(got):
            pytest.fail(f"player rc={rc} delivered {[(t, len(v)) for t, v in got.items()]}; stderr: {err}")
        return got, rc, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ex.remove_node(node)
        node.destroy_node()


def _same_cdr(received: list, sent: list) -> bool:
    """Byte-identical payloads, up to the <4 zero bytes of padding DDS appends to a CDR message."""
    return len(received) == len(sent) and all(
        r[: len(s)] == s and len(r) - len(s) < 4 and not any(r[len(s):]) for r, s in zip(received, sent))


def test_play_delivers_every_message_in_order_with_clock(ros, bag):
    path, ref = bag
    n_a, n_b = len(ref[TA]), len(ref[TB])
    got, rc, err = _play_into(
        ros, [path, "--rate", "2", "--wait-for-subscribers", "1"], {TA: String, TB: Image},
        lambda g: len(g[TA]) >= n_a and len(g[TB]) >= n_b)
    assert rc == 0, err
    assert _same_cdr(got[TA], [raw for _, raw in ref[TA]])  # the bag's bytes, in order
    assert _same_cdr(got[TB], [raw for _, raw in ref[TB]])
    clock = got["/clock"]
    assert clock == sorted(clock) and clock[0] >= T0
    assert set(A_TIMES + B_TIMES) <= set(clock)  # a tick at every message time
    assert clock[-1] == max(A_TIMES + B_TIMES)
    assert len(clock) > 2 * (n_a + n_b)  # ticks between messages too (100 Hz of bag time)
    # Playback cannot be faster than bag time / rate: the player sleeps until each message is due.
    wall = float(re.search(r"wall ([0-9.]+) s", err).group(1))
    assert wall >= (max(A_TIMES) - T0) / 1e9 / 2 - 1e-3


def test_window_topic_selection_and_remap(ros, bag):
    path, ref = bag
    renamed = f"{NS}/renamed"
    # Window [0.3, 0.7) s: a3..a6 (the start is inclusive, the end exclusive); /b left out.
    want = [raw for t, raw in ref[TA] if T0 + 300_000_000 <= t < T0 + 700_000_000]
    assert len(want) == 4
    got, rc, err = _play_into(
        ros, [path, "--start", "0.3", "--duration", "0.4", "--topics", TA, "--remap", f"{TA}:={renamed}",
              "--rate", "4", "--wait-for-subscribers", "1"],
        {renamed: String, TA: String, TB: Image}, lambda g: len(g[renamed]) >= 4)
    assert rc == 0, err
    assert _same_cdr(got[renamed], want)
    assert got[TA] == [] and got[TB] == []
    assert min(got["/clock"]) >= T0 + 300_000_000 and max(got["/clock"]) == T0 + 600_000_000


def test_loop_replays_until_stopped(ros, bag):
    path, ref = bag
    got, rc, err = _play_into(ros, [path, "--loop", "--rate", "10", "--topics", TA, "--wait-for-subscribers", "1"],
                              {TA: String}, lambda g: len(g[TA]) >= 25, stop_when_done=True)
    assert rc == 0, err  # SIGTERM stops cleanly
    one_pass = [raw for _, raw in ref[TA]]
    assert _same_cdr(got[TA][:20], one_pass + one_pass)
    assert _same_cdr(got[TA], (one_pass * (len(got[TA]) // 10 + 1))[: len(got[TA])])


def _run_cli(*args):
    return subprocess.run(_player_cmd(*args), cwd=REPO, capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, ROS_DOMAIN_ID=str(random.randint(1, 200))))


def test_bad_input_fails_with_one_line(tmp_path, bag):
    path, _ = bag
    missing = tmp_path / "no_such_bag"
    r = _run_cli(missing)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and str(missing) in r.stderr
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: [not: valid: yaml")
    r = _run_cli(broken)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "broken" in r.stderr
    r = _run_cli(path, "--topics", "/nope")
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "/nope" in r.stderr
    r = _run_cli(path, "--start", "5")
    assert r.returncode != 0 and "beyond the end" in r.stderr
    r = _run_cli(path, "--remap", "no-arrow")
    assert r.returncode == 2 and "/from:=/to" in r.stderr


def test_select_resolves_windows_and_remaps():
    types = {"/a": "std_msgs/msg/String", "/b": "sensor_msgs/msg/Image"}
    sel = play.select(types, 10_000, 20_000, None, [], 0.0, None)
    assert sel.lo_ns == 10_000 and sel.hi_ns == 20_001 and set(sel.outputs) == {"/a", "/b"}
    sel = play.select(types, 0, 5 * 10**9, ["/b,/a"], [("/a", "/z")], 1.5, 2.0)
    assert (sel.lo_ns, sel.hi_ns) == (1_500_000_000, 3_500_000_000)
    assert sel.outputs == {"/a": ("/z", "std_msgs/msg/String"), "/b": ("/b", "sensor_msgs/msg/Image")}
    with pytest.raises(KeyError, match="/c"):
        play.select(types, 0, 10, ["/c"])
    with pytest.raises(KeyError, match="remap source /c"):
        play.select(types, 0, 10, None, [("/c", "/d")])
    with pytest.raises(ValueError, match="both be published on /b"):
        play.select(types, 0, 10, None, [("/a", "/b")])
    with pytest.raises(ValueError, match="/clock"):
        play.select(types, 0, 10, None, [("/a", "/clock")])
    assert play.wall_offset(3_000_000_000, 1_000_000_000, 4.0) == 0.5
    assert play.parse_remap(" /x:=/y ") == ("/x", "/y")
    with pytest.raises(argparse.ArgumentTypeError):
        play.parse_remap("/x=/y")
    with pytest.raises(ValueError, match="no_pkg/msg/Nope"):
        play.message_class("no_pkg/msg/Nope", "/t")
    assert play.message_class("std_msgs/msg/String", "/t") is String


def _frames_bag(path: Path, n: int, env: str) -> None:
    import numpy as np

    from bags_tools.frames import write_bag
    from bags_tools.records import FrameRecord

    write_bag([FrameRecord(stamp=1.0 + k, env=env, image=np.full((4, 6, 3), k, np.uint8), index=k)
               for k in range(n)], path, quiet=True)


def test_a_subscriber_that_joins_after_the_first_environment_still_receives_it(ros, tmp_path, spawn):
    from rclpy.qos import DurabilityPolicy

    from bags_tools.records import TOPIC_ENVIRONMENT, TOPIC_IMAGE

    bag = tmp_path / "envs"
    _frames_bag(bag, 30, "first_env")  # one environment message, at the first frame; 29 s of images after it
    ctx, domain = ros
    env_out, img_out = f"{NS}/late/environment", f"{NS}/late/image"
    node = rclpy.create_node(f"play_late_{uuid.uuid4().hex[:8]}", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    images, envs = [], []
    reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, img_out, images.append, reliable)
    proc = spawn(_player_cmd(bag, "--topics", TOPIC_ENVIRONMENT, TOPIC_IMAGE, "--remap", f"{TOPIC_ENVIRONMENT}:={env_out}",
                             "--remap", f"{TOPIC_IMAGE}:={img_out}", "--clock-hz", "0"),
                 cwd=REPO, env=dict(os.environ, ROS_DOMAIN_ID=str(domain)))
    try:
        end = time.monotonic() + DEADLINE_S
        # An image stamped after the first frame: the environment (logged at the first frame) is out.
        while not any(m.header.stamp.sec >= 2 for m in images) and time.monotonic() < end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        assert any(m.header.stamp.sec >= 2 for m in images), proc.stderr.read() if proc.poll() is not None else ""
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(String, env_out, envs.append, latched)
        while not envs and time.monotonic() < end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        assert [m.data for m in envs] == ["first_env"]
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        ex.remove_node(node)
        node.destroy_node()


def test_a_corrupt_bag_is_refused_before_playing(tmp_path):
    bag = tmp_path / "c"
    _frames_bag(bag, 4, "e")
    mcap = bag / "c.mcap"
    data = bytearray(mcap.read_bytes())
    at = data.index(bytes([2]) * 72)  # the pixels of frame 2
    data[at:at + 72] = bytes([0xFD]) * 72
    mcap.write_bytes(bytes(data))
    r = _run_cli(bag)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1
    assert "chunk CRC mismatch" in r.stderr and "c.mcap" in r.stderr


def test_tf_static_is_latched_whatever_qos_the_bag_recorded(tmp_path):
    # a bag recorded without QoS metadata (converted from ROS 1, an older recorder): tf2's static
    # transforms are published once, so a replay must latch them all the same
    from bags_tools import typestore as ts
    from bags_tools.bag_reader import open_reader
    from bags_tools.bag_writer import BagWriter
    from bags_tools.records import TOPIC_TF_STATIC

    with BagWriter(tmp_path / "b") as w:
        w.write(TOPIC_TF_STATIC, ts.TF_MESSAGE, 5, ts.tf_message([("base_link", "cam", [0, 0, 1, 0, 0, 0, 1])], 5))
        w.write("/chatter", ts.STRING, 6, ts.string_msg("x"))
    with open_reader(tmp_path / "b") as reader:
        assert play.latched_topics(reader.connections) == {TOPIC_TF_STATIC}


def test_a_subscriber_that_joins_late_still_receives_the_synthetic_bags_tf_static(ros, tmp_path, spawn):
    from rclpy.qos import DurabilityPolicy
    from tf2_msgs.msg import TFMessage

    from bags_tools.frames import write_bag
    from bags_tools.records import TOPIC_IMAGE, TOPIC_TF_STATIC
    from bags_tools.synth import world
    from bags_tools.synth.mounting import BASE_FRAME, CAMERA_FRAME, OPTICAL_FRAME

    bag = tmp_path / "synth"
    write_bag(world.generate(0, ["city"], 30, (16, 24), rate_hz=1.0), bag, quiet=True)  # 29 s after the mount
    ctx, domain = ros
    tf_out, img_out = f"{NS}/late/tf_static", f"{NS}/late/image"
    node = rclpy.create_node(f"play_tf_{uuid.uuid4().hex[:8]}", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    images, tfs = [], []
    reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, img_out, images.append, reliable)
    proc = spawn(_player_cmd(bag, "--topics", TOPIC_TF_STATIC, TOPIC_IMAGE, "--remap", f"{TOPIC_TF_STATIC}:={tf_out}",
                             "--remap", f"{TOPIC_IMAGE}:={img_out}", "--clock-hz", "0"),
                 cwd=REPO, env=dict(os.environ, ROS_DOMAIN_ID=str(domain)))
    try:
        end = time.monotonic() + DEADLINE_S
        t1 = world.DEFAULT_START_STAMP + 1
        while not any(m.header.stamp.sec >= t1 for m in images) and time.monotonic() < end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        assert any(m.header.stamp.sec >= t1 for m in images), proc.stderr.read() if proc.poll() is not None else ""
        # as tf2's static listener subscribes
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(TFMessage, tf_out, tfs.append, latched)
        while not tfs and time.monotonic() < end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        assert len(tfs) == 1
        assert [(t.header.frame_id, t.child_frame_id) for t in tfs[0].transforms] == [
            (BASE_FRAME, CAMERA_FRAME), (CAMERA_FRAME, OPTICAL_FRAME)]
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        ex.remove_node(node)
        node.destroy_node()
