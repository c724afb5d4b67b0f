"""One-file, atomic, pickle-free checkpoints of the lifelong learner.

File layout::

    MAGIC (16 bytes) | sha256(payload) (32 bytes) | payload

``payload`` is ``torch.save`` of a tree of dicts / lists / tuples / tensors /
str / int / float / bool / None, read back with ``torch.load(weights_only=True)``
(loading never runs code from the file). numpy arrays (the memory's state)
travel as ``{'__ndarray__': dtype, 'shape': [...], 'data': uint8 tensor}``
and come back bit-identical. The digest makes any truncation or corruption a
ValueError naming the file instead of an obscure unpickling error (or, worse,
a silently half-read state). Files are written with
``airloop_core.atomic.atomic_open``: a reader sees the old checkpoint or the new
one. The payload is streamed into the file (and hashed on the way), never held
whole in memory as one ``bytes``.
"""

from __future__ import annotations

import hashlib
import io
import os
import stat
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_open

MAGIC = b"AIRLOOP-CKPT-v1\n"
_ND = "__ndarray__"
_DIGEST = 32


def _pack(obj, where: str = "state"):
    """Replace numpy arrays / scalars by weights_only-safe values (recursively)."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TypeError(f"{where}: object arrays cannot be checkpointed")
        raw = np.ascontiguousarray(obj).tobytes()
        data = torch.frombuffer(bytearray(raw), dtype=torch.uint8) if raw else torch.empty(0, dtype=torch.uint8)
        return {_ND: obj.dtype.str, "shape": list(obj.shape), "data": data}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        if _ND in obj:
            raise ValueError(f"{where}: key {_ND!r} is reserved")
        out = {}
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: dict keys must be str or int, got {type(k).__name__}")
            out[k] = _pack(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        seq = [_pack(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return seq if isinstance(obj, list) else tuple(seq)
    if obj is None or isinstance(obj, (str, bool, int, float, torch.Tensor)):
        return obj
    raise TypeError(f"{where}: cannot checkpoint a {type(obj).__name__}")


def _unpack(obj):
    if isinstance(obj, dict):
        if _ND in obj:
            dt = np.dtype(obj[_ND])
            buf = obj["data"].numpy().tobytes()
            return np.frombuffer(buf, dtype=dt).reshape(obj["shape"]).copy()
        return {k: _unpack(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_unpack(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_unpack(v) for v in obj)
    return obj


def is_checkpoint(path: str | os.PathLike) -> bool:
    """True when ``path`` is a regular file starting with this project's checkpoint header.

    Reads only the header (no digest check): the question is whose file it is,
    e.g. before overwriting it, not whether it is intact. Symlinks are not followed.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        return os.read(fd, len(MAGIC)) == MAGIC
    except OSError:
        return False
    finally:
        os.close(fd)


def write_payload(state: dict, sink) -> None:
    """Stream the payload of a checkpoint of ``state`` into ``sink`` (anything with ``write`` and
    ``flush``: a file, a hashing writer, a pipe's frame writer)."""
    if not isinstance(state, dict):
        raise TypeError(f"checkpoint state must be a dict, got {type(state).__name__}")
    torch.save(_pack(state), sink)


def state_to_bytes(state: dict) -> bytes:
    """The payload of a checkpoint of ``state``: also how a state travels between processes."""
    buf = io.BytesIO()
    write_payload(state, buf)
    return buf.getvalue()


class _HashingWriter:
    """Passes writes to ``fh`` and hashes them: the digest of a payload streamed into a file."""

    def __init__(self, fh):
        self.fh = fh
        self.sha = hashlib.sha256()

    def write(self, data) -> int:
        self.sha.update(data)
        return self.fh.write(data)

    def flush(self) -> None:
        self.fh.flush()


def state_from_bytes(payload, source: str = "state") -> dict:
    """:func:`state_to_bytes`'s input back (weights only: no code runs); ValueError naming ``source``.

    ``payload``: the bytes, or a seekable binary file holding them (read from its start).
    """
    try:
        if hasattr(payload, "read"):
            payload.seek(0)
            state = torch.load(payload, map_location="cpu", weights_only=True)
        else:
            state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except Exception as e:  # a valid digest over an unreadable payload: written by something else
        raise ValueError(f"{source} payload is unreadable: {e}") from e
    if not isinstance(state, dict):
        raise ValueError(f"{source} holds a {type(state).__name__}, not a dict")
    return _unpack(state)


def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """Write ``state`` (see module docstring for what it may hold) to ``path`` atomically."""
    with atomic_open(path, "wb") as fh:   # write_payload refuses a bad state; the temporary goes with it
        fh.write(MAGIC + bytes(_DIGEST))   # the digest's place, filled in once the payload is written
        sink = _HashingWriter(fh)
        write_payload(state, sink)
        fh.seek(len(MAGIC))
        fh.write(sink.sha.digest())
        fh.seek(0, os.SEEK_END)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a file written by :func:`save_checkpoint`.

    FileNotFoundError when absent; ValueError naming the file when it is not an
    AirLoop checkpoint, is truncated or corrupt.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    blob = p.read_bytes()
    if not blob.startswith(MAGIC):
        if len(blob) < len(MAGIC) and MAGIC.startswith(blob):
            raise ValueError(f"checkpoint {p} is truncated ({len(blob)} bytes)")
        raise ValueError(f"{p} is not an AirLoop checkpoint (bad header)")
    head = len(MAGIC) + _DIGEST
    if len(blob) <= head:
        raise ValueError(f"checkpoint {p} is truncated ({len(blob)} bytes)")
    digest, payload = blob[len(MAGIC):head], blob[head:]
    if hashlib.sha256(payload).digest() != digest:
        raise ValueError(f"checkpoint {p} is truncated or corrupt (checksum mismatch, {len(blob)} bytes)")
    return state_from_bytes(payload, f"checkpoint {p}")
