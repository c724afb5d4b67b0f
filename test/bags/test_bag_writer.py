"""bags_tools.bag_writer: what rosbag2 Jazzy writes (distro, type hashes, offered QoS), and no litter."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from bags_tools import typestore as ts
from bags_tools.bag_writer import LOCK_NAME, BagWriter, partial_dirs, remove_stale_partials
from bags_tools.frames import read_frames, write_bag
from bags_tools.records import TOPIC_ENVIRONMENT, TOPIC_IMAGE, FrameRecord

REPO = Path(__file__).resolve().parents[2]


def make_records(n=3):
    rng = np.random.default_rng(1)
    return [FrameRecord(stamp=5.0 + 0.1 * i, env="hall", image=rng.integers(0, 256, (16, 20, 3), dtype=np.uint8),
                        index=i, pose=np.array([i, 0, 0, 0, 0, 0, 1.0])) for i in range(n)]


def _channels(mcap: Path) -> dict:
    with open(mcap, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    return {c.topic: (summary.schemas[c.schema_id].name, c.metadata) for c in summary.channels.values()}, meta


def _wheel_hash(msgtype: str) -> str:
    """The RIHS01 hash the installed ROS 2 message package ships for ``msgtype`` (its .json description)."""
    pkg, _, name = msgtype.split("/")
    path = Path(sys.prefix) / "share" / pkg / "msg" / f"{name}.json"
    if not path.is_file():
        pytest.skip(f"{path} not installed: no reference type hash")
    hashes = {h["type_name"]: h["hash_string"] for h in json.loads(path.read_text())["type_hashes"]}
    return hashes[msgtype]


def test_bag_says_jazzy_and_channels_carry_the_installed_type_hashes(tmp_path):
    write_bag(make_records(), tmp_path / "b")
    info = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["ros_distro"] == "jazzy" and info["version"] == 9
    channels, meta = _channels(tmp_path / "b" / "b.mcap")
    assert yaml.safe_load(meta["rosbag2"]["serialized_metadata"])["ros_distro"] == "jazzy"
    assert len(channels) == 4
    for topic, (msgtype, md) in channels.items():
        assert md["topic_type_hash"] == _wheel_hash(msgtype), topic
        assert md["topic_type_hash"].startswith("RIHS01_")
    by_topic = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in info["topics_with_message_count"]}
    assert by_topic[TOPIC_IMAGE]["type_description_hash"] == _wheel_hash(ts.IMAGE)


def test_environment_is_recorded_with_a_latched_offered_qos(tmp_path):
    write_bag(make_records(), tmp_path / "b")
    channels, _ = _channels(tmp_path / "b" / "b.mcap")
    (env_qos,) = yaml.safe_load(channels[TOPIC_ENVIRONMENT][1]["offered_qos_profiles"])
    assert env_qos["durability"] == "transient_local" and env_qos["reliability"] == "reliable"
    assert yaml.safe_load(channels[TOPIC_IMAGE][1]["offered_qos_profiles"]) == []
    info = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    by_topic = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in info["topics_with_message_count"]}
    assert by_topic[TOPIC_ENVIRONMENT]["offered_qos_profiles"][0]["durability"] == "transient_local"


_CHILD = """
import sys
from bags_tools import typestore as ts
from bags_tools.bag_writer import BagWriter
w = BagWriter(sys.argv[1]).__enter__()
w.write("/chatter", ts.STRING, 1, ts.string_msg("x" * 100000))
print(w._tmp_root, flush=True)
sys.stdin.read()  # until killed
"""


def test_a_killed_writers_partial_is_removed_by_the_next_write(tmp_path, spawn):
    target = tmp_path / "bag"
    proc = spawn([sys.executable, "-c", _CHILD, str(target)], cwd=REPO, stdin=-1)
    partial = Path(proc.stdout.readline().strip())
    assert partial.parent == tmp_path and (partial / LOCK_NAME).is_file(), proc.stderr.read()
    assert remove_stale_partials(target) == []  # its writer is alive: left alone
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert partial_dirs(target) == [partial]  # the litter kill -9 leaves
    write_bag(make_records(), target)
    assert partial_dirs(target) == [] and not partial.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    assert len(list(read_frames(target))) == 3


def test_only_this_targets_unlocked_partials_are_removed(tmp_path):
    target = tmp_path / "bag"
    foreign = [tmp_path / ".bag.partial-0123abcd.x", tmp_path / ".bag.partial-nothex!!", tmp_path / ".bagx.partial-0123abcd"]
    for d in foreign:
        d.mkdir()
        (d / LOCK_NAME).touch()
    no_lock = tmp_path / ".bag.partial-89abcdef"  # our pattern, but no lock file: not provably ours
    no_lock.mkdir()
    stale = tmp_path / ".bag.partial-00ff00ff"
    stale.mkdir()
    (stale / LOCK_NAME).touch()
    (stale / "bag").mkdir()
    with BagWriter(target) as live:  # entering cleans up: the stale one only
        assert not stale.exists()
        assert all(d.is_dir() for d in foreign) and no_lock.is_dir()
        assert remove_stale_partials(target) == [] and live._tmp_root.is_dir()  # a live writer's stays
        live.write("/chatter", ts.STRING, 1, ts.string_msg("hi"))
    assert all(d.is_dir() for d in foreign) and no_lock.is_dir() and not stale.exists()
    assert target.is_dir()
