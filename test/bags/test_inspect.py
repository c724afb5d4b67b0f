"""bags_tools.inspect: counts, rates, environments; damaged bags fail."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from bags_tools.bag_reader import BagFormatError
from bags_tools.frames import write_bag
from bags_tools.inspect import format_report, inspect_bag
from bags_tools.records import TOPIC_ENVIRONMENT, TOPIC_GROUND_TRUTH, TOPIC_IMAGE, TOPIC_ODOM, FrameRecord


def records(n=9):
    # 3 envs of 3 frames each at 4 Hz from 2.0 s
    return [FrameRecord(stamp=2.0 + 0.25 * i, env=f"env{i // 3}", image=np.full((8, 8, 3), i, np.uint8),
                        index=i % 3, pose=np.array([i, 0, 0, 0, 0, 0, 1.0])) for i in range(n)]


@pytest.fixture
def bag(tmp_path):
    out = tmp_path / "b"
    write_bag(records(), out)
    return out


def test_inspect_reports_topics_rates_and_environments(bag):
    info = inspect_bag(bag)
    assert info["message_count"] == 3 + 9 * 3
    assert info["start"] == 2.0 and info["end"] == 4.0 and info["duration"] == 2.0
    topics = {t["topic"]: t for t in info["topics"]}
    assert set(topics) == {TOPIC_ENVIRONMENT, TOPIC_IMAGE, TOPIC_ODOM, TOPIC_GROUND_TRUTH}
    img = topics[TOPIC_IMAGE]
    assert (img["type"], img["count"], img["first"], img["last"]) == ("sensor_msgs/msg/Image", 9, 2.0, 4.0)
    assert img["rate_hz"] == pytest.approx(4.0)  # 8 intervals in 2 s
    assert topics[TOPIC_ENVIRONMENT]["rate_hz"] is None
    assert info["environments"] == [{"name": "env0", "start": 2.0}, {"name": "env1", "start": 2.75},
                                    {"name": "env2", "start": 3.5}]
    assert info["integrity"] == ["b.mcap: CRCs verified (1 chunks, data section, summary)"]
    text = format_report(info)
    assert "env1" in text and "4.000 Hz" in text and "/camera/image_raw" in text and "CRCs verified" in text
    json.dumps(info)  # serialisable


def test_truncated_and_corrupt_bags_fail(bag):
    mcap = bag / "b.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) - 100])
    with pytest.raises(BagFormatError, match="corrupt or truncated"):
        inspect_bag(bag)
    mcap.write_bytes(data[:200] + b"\xff" * 64 + data[264:])
    with pytest.raises(BagFormatError):
        inspect_bag(bag)


def test_metadata_count_mismatch_fails(bag):
    meta_path = bag / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if t["topic_metadata"]["name"] == TOPIC_IMAGE:
            t["message_count"] = 10
    meta_path.write_text(yaml.safe_dump(meta))
    with pytest.raises(BagFormatError, match="9 readable messages, metadata says 10"):
        inspect_bag(bag)
