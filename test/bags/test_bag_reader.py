"""bags_tools.bag_reader: opening (one AnyReader path), error types, and MCAP CRC verification."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer
from mcap.stream_reader import StreamReader
from rosbags.rosbag2 import StoragePlugin, Writer

from bags_tools import typestore as ts
from bags_tools.bag_reader import BagFormatError, open_reader, verify_bag, verify_mcap
from bags_tools.frames import write_bag
from bags_tools.records import FrameRecord

REPO = Path(__file__).resolve().parents[2]


def make_records(n=3, h=24, w=32, seed=0):
    rng = np.random.default_rng(seed)
    return [FrameRecord(stamp=10.0 + 0.1 * i, env="e", image=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                        index=i, pose=np.array([i, 0, 0, 0, 0, 0, 1.0])) for i in range(n)]


def test_open_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="bag not found"):
        open_reader(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagFormatError, match="no metadata.yaml"):
        open_reader(tmp_path / "empty")
    ros1 = tmp_path / "x.bag"
    ros1.write_bytes(b"#ROSBAG V2.0\n")
    with pytest.raises(BagFormatError, match="ROS 1 bag"):
        open_reader(ros1)
    write_bag(make_records(), tmp_path / "b")
    # a lone .mcap (no metadata.yaml) is read through its embedded metadata, as is the file itself
    (tmp_path / "lone").mkdir()
    (tmp_path / "lone" / "x.mcap").write_bytes((tmp_path / "b" / "b.mcap").read_bytes())
    for p in (tmp_path / "lone", tmp_path / "lone" / "x.mcap"):
        with open_reader(p, verify=True) as (conns, messages):
            assert sum(1 for _ in messages) == 1 + 3 * 3  # env + image, odom, ground truth
    mcap = tmp_path / "b" / "b.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagFormatError, match="corrupt or truncated"):
        with open_reader(tmp_path / "b") as (_, messages):
            list(messages)
    with pytest.raises(BagFormatError, match="corrupt or truncated"):
        open_reader(tmp_path / "b", verify=True)
    os.remove(mcap)
    with pytest.raises(BagFormatError):
        open_reader(tmp_path / "b")


def test_written_bags_carry_crcs_that_the_mcap_reader_validates(tmp_path):
    write_bag(make_records(), tmp_path / "b")
    mcap = tmp_path / "b" / "b.mcap"
    (info,) = verify_bag(tmp_path / "b")
    assert info.crcs and info.chunks >= 1
    with open(mcap, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert len(reader.get_summary().chunk_indexes) >= 1
        n = sum(1 for _ in reader.iter_messages())
    assert n == 10
    seen = {}
    for rec in StreamReader(str(mcap), emit_chunks=True).records:
        if isinstance(rec, Chunk):
            seen["chunk"] = rec.uncompressed_crc
        elif isinstance(rec, DataEnd):
            seen["data"] = rec.data_section_crc
        elif isinstance(rec, Footer):
            seen["summary"] = rec.summary_crc
    assert all(seen[k] != 0 for k in ("chunk", "data", "summary")), seen


def _flip(path: Path, at: int, n: int = 400) -> None:
    data = bytearray(path.read_bytes())
    for k in range(at, min(at + n, len(data))):
        data[k] ^= 0xFF
    path.write_bytes(bytes(data))


def test_flipped_bytes_are_reported_as_the_first_bad_record(tmp_path):
    out = tmp_path / "b"
    write_bag(make_records(n=4, h=48, w=64), out)
    mcap = out / "b.mcap"
    # Inside the image data of the one chunk: the record framing stays readable, its CRC does not.
    data = mcap.read_bytes()
    at = data.index(bytes(make_records(n=4, h=48, w=64)[1].image.reshape(-1)[:64]))
    _flip(mcap, at)
    with pytest.raises(BagFormatError, match=r"chunk CRC mismatch in record #\d+ \(Chunk at byte \d+"):
        verify_mcap(mcap)
    r = subprocess.run([sys.executable, "-m", "bags_tools", "inspect", str(out)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and r.stdout == ""
    assert "chunk CRC mismatch" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_summary_corruption_is_found_too(tmp_path):
    out = tmp_path / "b"
    write_bag(make_records(), out)
    mcap = out / "b.mcap"
    with open(mcap, "rb") as fh:
        footer = [r for r in StreamReader(fh).records if isinstance(r, Footer)][0]
    # A byte of the channel records repeated in the summary (their topic names).
    data = mcap.read_bytes()
    at = data.index(b"/odom", footer.summary_start)
    _flip(mcap, at, 2)
    with pytest.raises(BagFormatError, match="summary section CRC mismatch"):
        verify_mcap(mcap)


def test_bag_written_without_crcs_verifies_as_absent(tmp_path):
    # rosbags' own MCAP writer leaves every CRC zero: nothing to check, and said so.
    store = ts.jazzy()
    with Writer(tmp_path / "plain", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/chatter", ts.STRING, typestore=store)
        w.write(c, 5, store.serialize_cdr(ts.string_msg("hi"), ts.STRING))
    (info,) = verify_bag(tmp_path / "plain")
    assert not info.crcs and "not verified" in info.describe()
    with open_reader(tmp_path / "plain", verify=True) as r:
        assert [(c.topic, t) for c, t, _ in r.messages()] == [("/chatter", 5)]
