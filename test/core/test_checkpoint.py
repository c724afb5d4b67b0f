"""airloop_core.checkpoint on its own: bit-exact round trip, what it refuses to write and to read."""

from __future__ import annotations

import hashlib
import io
import pickle

import numpy as np
import pytest
import torch

from airloop_core.checkpoint import MAGIC, load_checkpoint, save_checkpoint, state_from_bytes, state_to_bytes, write_payload


class _Evil:
    def __reduce__(self):  # would run code on a plain pickle.load
        return (print, ("pwned",))


def _forge(path, payload: bytes) -> None:
    """A file with a valid header and digest over an arbitrary payload."""
    path.write_bytes(MAGIC + hashlib.sha256(payload).digest() + payload)


def test_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    state = {
        "floats": rng.standard_normal((3, 4)).astype(np.float32),
        "f64_nan": np.array([np.nan, -0.0, np.inf]),
        "ints": np.arange(5, dtype=np.uint64),
        "strings": np.array(["a", "bcd"]),
        "empty": np.zeros((0, 3), dtype=np.int16),
        "scalar": np.float32(1.5),
        "fortran": np.asfortranarray(np.arange(6, dtype=np.int32).reshape(2, 3)),
        "tensor": torch.arange(4, dtype=torch.float32),
        "nested": {"list": [1, 2.5, "x", None, True], "tuple": (1, (2, 3)), 7: "int key"},
    }
    save_checkpoint(tmp_path / "c.ckpt", state)
    got = load_checkpoint(tmp_path / "c.ckpt")
    for k in ("floats", "f64_nan", "ints", "strings", "empty", "fortran"):
        assert got[k].dtype == state[k].dtype and got[k].shape == state[k].shape
        assert got[k].tobytes() == np.ascontiguousarray(state[k]).tobytes()
        assert got[k].flags.writeable
    assert got["scalar"] == 1.5 and isinstance(got["scalar"], float)
    assert torch.equal(got["tensor"], state["tensor"])
    assert got["nested"] == {"list": [1, 2.5, "x", None, True], "tuple": (1, (2, 3)), 7: "int key"}
    assert [p.name for p in tmp_path.iterdir()] == ["c.ckpt"]  # no temporaries


def test_a_streamed_save_is_the_same_file_as_header_digest_and_payload(tmp_path):
    # the payload is streamed into the file and hashed on the way; the file must still be exactly
    # MAGIC | sha256(payload) | payload, so that older files load and older readers read new ones
    state = {"w": torch.randn(300_000), "a": np.arange(1000, dtype=np.int64), "meta": {"v": 3}}
    save_checkpoint(tmp_path / "c.ckpt", state)
    payload = state_to_bytes(state)
    assert (tmp_path / "c.ckpt").read_bytes() == MAGIC + hashlib.sha256(payload).digest() + payload


def test_a_state_reads_back_from_a_file_holding_its_payload(tmp_path):
    state = {"w": torch.arange(10.0), "a": np.eye(3)}
    with open(tmp_path / "p", "w+b") as fh:
        write_payload(state, fh)
        fh.seek(0, 2)   # read from the start whatever the position
        got = state_from_bytes(fh)
    assert torch.equal(got["w"], state["w"]) and np.array_equal(got["a"], state["a"])
    with open(tmp_path / "p", "r+b") as fh:
        fh.truncate(100)
        with pytest.raises(ValueError, match="test payload is unreadable"):
            state_from_bytes(fh, "test")


@pytest.mark.parametrize("state, exc, msg", [
    ([1, 2], TypeError, "must be a dict"),
    ({"a": np.array([object()])}, TypeError, r"state\.a: object arrays"),
    ({"a": {"__ndarray__": 1}}, ValueError, "reserved"),
    ({(1, 2): 0}, TypeError, "keys must be str or int"),
    ({"a": {1, 2}}, TypeError, r"state\.a: cannot checkpoint a set"),
])
def test_refuses_to_write(tmp_path, state, exc, msg):
    with pytest.raises(exc, match=msg):
        save_checkpoint(tmp_path / "c.ckpt", state)
    assert list(tmp_path.iterdir()) == []


def test_refuses_to_read_broken_files(tmp_path):
    p = tmp_path / "c.ckpt"
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_checkpoint(p)
    save_checkpoint(p, {"x": np.arange(100)})
    blob = p.read_bytes()
    cases = [
        (MAGIC[:5], "truncated"),
        (MAGIC + b"\0" * 10, "truncated"),
        (b"PK\x03\x04 a zip file", "not an AirLoop checkpoint"),
        (blob[:-7], "checksum mismatch"),
        (blob[:-1] + bytes([blob[-1] ^ 1]), "checksum mismatch"),
    ]
    for data, msg in cases:
        p.write_bytes(data)
        with pytest.raises(ValueError, match=msg):
            load_checkpoint(p)


def test_payload_never_runs_code(tmp_path, capsys):
    p = tmp_path / "c.ckpt"
    buf = io.BytesIO()
    torch.save({"x": _Evil()}, buf)  # a valid digest over a pickle with a callable
    _forge(p, buf.getvalue())
    with pytest.raises(ValueError, match="payload is unreadable"):
        load_checkpoint(p)
    _forge(p, pickle.dumps({"x": _Evil()}, protocol=2))
    with pytest.raises(ValueError, match="payload is unreadable"):
        load_checkpoint(p)
    assert "pwned" not in capsys.readouterr().out
    buf = io.BytesIO()
    torch.save([1, 2], buf)
    _forge(p, buf.getvalue())
    with pytest.raises(ValueError, match="holds a list, not a dict"):
        load_checkpoint(p)


def test_is_checkpoint_reads_only_the_header(tmp_path):
    from airloop_core.checkpoint import is_checkpoint
    save_checkpoint(tmp_path / "c.ckpt", {"a": 1})
    (tmp_path / "other.txt").write_bytes(b"not ours")
    (tmp_path / "link").symlink_to(tmp_path / "c.ckpt")
    assert is_checkpoint(tmp_path / "c.ckpt")
    assert not is_checkpoint(tmp_path / "other.txt") and not is_checkpoint(tmp_path / "missing")
    assert not is_checkpoint(tmp_path / "link") and not is_checkpoint(tmp_path)  # links, folders: not files of ours
