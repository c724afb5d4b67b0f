"""Large payloads between the node and its learner process as frame streams (payload_stream.py), and
the node's restore point built from one (learner_process.py): real socket pairs, real files."""

from __future__ import annotations

import io
import os
import socket
import tempfile
import threading
from multiprocessing.connection import Connection

import numpy as np
import pytest
import torch

from airloop_core.checkpoint import state_from_bytes, state_to_bytes
from airloop_ros.pipeline.training.learner_process import LearnerProcess
from airloop_ros.pipeline.training.payload_stream import (
    CHUNK,
    FrameWriter,
    receive,
    send_file,
    send_payload,
    send_state,
    spool,
)


class _Frames:
    """A connection's sending side that records the frames."""

    def __init__(self):
        self.frames: list[bytes] = []

    def send_bytes(self, data) -> None:
        self.frames.append(bytes(data))


def _state():
    return {"big": torch.randn(CHUNK // 4 + 1000), "small": torch.arange(7.0),
            "memory": {"items": np.random.default_rng(0).integers(0, 255, (50, 1000), dtype=np.uint8)},
            "version": 12, "name": "meadow"}


def _pipe():
    a, b = socket.socketpair()
    return Connection(a.detach()), Connection(b.detach())


def _same(got: dict, want: dict) -> None:
    assert torch.equal(got["big"], want["big"]) and torch.equal(got["small"], want["small"])
    assert np.array_equal(got["memory"]["items"], want["memory"]["items"])
    assert (got["version"], got["name"]) == (want["version"], want["name"])


def test_a_state_streams_as_its_checkpoint_payload_in_frames_ending_with_one_empty_frame():
    state = _state()
    out = _Frames()
    send_state(out, state)
    *body, end = out.frames
    assert end == b"" and all(body)   # the only empty frame ends the stream
    assert b"".join(body) == state_to_bytes(state)
    # small writes are gathered into frames of at most CHUNK; a storage of CHUNK or more is a frame by itself
    big = state["big"].numel() * 4
    assert big > CHUNK and big in [len(f) for f in body]
    assert all(len(f) <= CHUNK or len(f) == big for f in body)
    assert len(body) <= 4   # torch.save wrote dozens of pieces


def test_a_stream_over_a_real_pipe_reads_back_into_memory_and_into_a_spooled_file():
    state = _state()
    for sink in (io.BytesIO(), spool()):
        tx, rx = _pipe()
        t = threading.Thread(target=send_state, args=(tx, state))   # the pipe's buffer is far smaller
        t.start()
        n = receive(rx, sink)
        t.join()
        assert n == len(state_to_bytes(state))
        _same(state_from_bytes(sink), state)
        sink.close()
        tx.close()
        rx.close()


def test_bytes_and_files_stream_unchanged_and_an_empty_write_never_ends_a_stream(tmp_path):
    data = os.urandom(2 * CHUNK + 123)
    out = _Frames()
    send_payload(out, data)
    assert b"".join(out.frames) == data and out.frames[-1] == b"" and all(out.frames[:-1])
    path = tmp_path / "p"
    path.write_bytes(data)
    out = _Frames()
    with open(path, "rb") as fh:
        fh.read(10)   # a file is sent from its start whatever its position
        send_file(out, fh)
    assert b"".join(out.frames) == data and out.frames.count(b"") == 1
    out = _Frames()
    w = FrameWriter(out)
    w.write(b"ab")
    w.write(b"")
    w.write(b"cd")
    w.close()
    assert out.frames == [b"abcd", b""]


def test_a_sender_gone_mid_stream_is_an_error_not_a_short_payload():
    tx, rx = _pipe()
    tx.send_bytes(b"x" * 100)
    tx.close()
    with pytest.raises(EOFError):
        receive(rx, io.BytesIO())
    rx.close()


def test_a_spooled_file_leaves_nothing_on_disk(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    fh = spool()
    fh.write(b"restore point")
    assert os.listdir(tmp_path) == []   # unlinked while open: no crash can leave it behind
    fh.seek(0)
    assert fh.read() == b"restore point"
    fh.close()


def test_a_restore_point_replaces_the_old_one_only_when_its_stream_is_complete(rig):
    r = rig()
    lp = LearnerProcess(r.trainer.config, r.trainer.latest.model, log_size=8)
    old = spool()
    old.write(b"the old restore point")
    lp._set_restore(old)
    lp.restore_version = 3
    for i in range(1, 5):
        lp.log.append(("push", i, None))
    state = _state()

    # the child dies while streaming a new restore point: the old one stays, and the log with it
    tx, lp.conn = _pipe()
    lp._checkpoints = {9}
    tx.send(("state", 9, 2, 40))
    tx.send_bytes(state_to_bytes(state)[:1000])
    tx.close()
    lp.poll()
    assert lp.restore is old and not old.closed and lp.restore_version == 3
    old.seek(0)
    assert old.read() == b"the old restore point"
    assert [m[1] for m in lp.log] == [1, 2, 3, 4]

    # a complete stream: it is the restore point now, the old file is closed, the log cut at its seq
    tx, lp.conn = _pipe()
    lp._checkpoints = {10}
    t = threading.Thread(target=lambda: (tx.send(("state", 10, 2, 41)), send_state(tx, state)))
    t.start()
    while t.is_alive() or lp.conn.poll():
        lp.poll()
    t.join()
    assert lp.restore is not old and old.closed and lp.restore_version == 41
    _same(state_from_bytes(lp.restore), state)
    assert [m[1] for m in lp.log] == [3, 4]
    tx.close()
    lp.release()
    assert lp.restore is None
