"""Fleet authentication: every shared keyframe signed with the fleet key, checked before anything is stored.

A fleet key is a file (``fleet.key_file``) of at least :data:`MIN_KEY_BYTES` bytes that only
its owner may read (mode ``0600`` or stricter): the parameter names the file, never the key.
Every robot of the fleet holds the same file. The sender signs each
``airloop_msgs/SharedKeyframe`` with HMAC-SHA256 over :func:`signed_bytes` (every field but
the signature, its ``sequence`` included: one more per message within a session). A receiver
holding the key refuses a message whose signature does not verify before it reads
anything else of it, so a peer without the key cannot store keyframes, move a robot to a new
session, or advance its keyframe ids or sequence; a verified message whose sequence is not
above the last one of its robot and session is a replay (:class:`airloop_ros.fleet.sharing.FleetStore`).

What it does not do: encrypt (anyone on the DDS domain still reads the keyframes; SROS2 /
DDS Security is the transport-level answer, not available from the PyPI wheels), or protect
against a robot that holds the key (a compromised robot can sign anything).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import struct

import numpy as np

__all__ = ["MAX_KEY_BYTES", "MIN_KEY_BYTES", "SIGNATURE_BYTES", "read_key", "sign", "signed_bytes", "verify"]

MIN_KEY_BYTES = 16
MAX_KEY_BYTES = 4096
SIGNATURE_BYTES = 32


def read_key(path: str) -> bytes:
    """The fleet key in ``path``; ValueError naming the file and what is wrong with it."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise ValueError(f"fleet.key_file {path!r}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"fleet.key_file {path!r} is not a regular file")
    if st.st_mode & 0o077:
        raise ValueError(f"fleet.key_file {path!r} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}): "
                         "chmod 600 it")
    if st.st_uid != os.getuid():
        raise ValueError(f"fleet.key_file {path!r} belongs to uid {st.st_uid}, not this process's {os.getuid()}")
    if not MIN_KEY_BYTES <= st.st_size <= MAX_KEY_BYTES + 2:
        raise ValueError(f"fleet.key_file {path!r} holds {st.st_size} bytes; a key is {MIN_KEY_BYTES}.."
                         f"{MAX_KEY_BYTES} bytes (e.g. head -c 32 /dev/urandom | base64 > key)")
    with open(path, "rb") as f:
        key = f.read(MAX_KEY_BYTES + 3).strip()
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"fleet.key_file {path!r} holds {len(key)} bytes after stripping whitespace; at least "
                         f"{MIN_KEY_BYTES} needed")
    return key


def _blob(b) -> bytes:
    b = b if isinstance(b, bytes) else bytes(b)
    return struct.pack("<Q", len(b)) + b


def _text(s: str) -> bytes:
    return _blob(s.encode("utf-8"))


def _array(a, dtype) -> bytes:
    return _blob(np.ascontiguousarray(np.asarray(a, dtype)).tobytes())


def signed_bytes(msg) -> bytes:
    """What the signature covers: every field of an ``airloop_msgs/SharedKeyframe`` but ``signature``,
    each length-prefixed, in the message's order (one byte string per content)."""
    parts = [
        b"airloop-fleet-v1",
        struct.pack("<qQ", int(msg.header.stamp.sec), int(msg.header.stamp.nanosec)), _text(msg.header.frame_id),
        _text(msg.robot_id), struct.pack("<QQQ", int(msg.session), int(msg.sequence), int(msg.keyframe_id)),
        _text(msg.environment), _text(msg.model_family),
        struct.pack("<IQ", int(msg.descriptor_dim), int(msg.model_version)), _blob(msg.descriptor_fp16),
        _text(msg.feature_kind), struct.pack("<II", int(msg.image_height), int(msg.image_width)),
        _array(msg.k, "<f8"), _array(msg.keypoints, "<f4"), _blob(msg.local_descriptors), _blob(msg.depth_fp16),
        _blob(msg.colours), _array(msg.white, "<f4"),
    ]
    return b"".join(parts)


def sign(key: bytes, msg) -> None:
    """Set ``msg.signature`` (HMAC-SHA256 of :func:`signed_bytes`)."""
    msg.signature = hmac.new(key, signed_bytes(msg), hashlib.sha256).digest()


def verify(key: bytes, msg) -> bool:
    """Whether ``msg.signature`` is the key's signature of the message (constant-time compare)."""
    got = msg.signature if isinstance(msg.signature, bytes) else bytes(msg.signature)
    if len(got) != SIGNATURE_BYTES:
        return False
    return hmac.compare_digest(got, hmac.new(key, signed_bytes(msg), hashlib.sha256).digest())
