"""The keyframe store: one append-only file of per-keyframe blobs (thumbnails, verification features).

What the database need not hold in RAM lives here, read back on demand by
offset (re-embedding reads thumbnails, verification reads a match's
features). RAM keeps descriptors, indexes and one offset per blob.

File: ``MAGIC`` (16 bytes) | store id (8 bytes) | 8 reserved bytes, then
records ``header | payload``; the header (:data:`_RECORD`) holds a record
magic, the keyframe id, the blob kind, the payload length and its CRC-32, so
a read checks that the bytes at an offset are the record asked for and
intact, and a torn append (a crash mid-write) is recognised as such.

Atomic states (see :mod:`airloop_ros.pipeline.training.state_file`): a node state ``X`` is the
state file ``X`` plus the store ``X.<store id>.kfstore`` in the same folder,
and the state records the store's id and its committed length. Only the
state file ``X`` ever refers to ``X.*.kfstore``, and a store file is only
ever appended to (never rewritten; a copy gets a new id and so a new name),
so a state written over an older one leaves the older one whole until the new
one has been renamed in: the store is made durable (fsync) first, the state
file is written atomically, and only then are the other stores of ``X``
removed (:func:`remove_unreferenced`). Opening a store for a state drops any
bytes past the committed length (a torn append, or records no state refers
to).

Opening a store for a state reads its header and size only, no walk over its
records: loading a state never costs time in proportion to the store (gigabytes
at 1e5 keyframes). That is safe because nothing is trusted without a check at
the moment it is used: the state's digest vouches for its offsets and the
committed length, a store shorter than that length is refused at open, and
every :meth:`KeyframeStore.read` checks the record at the offset (magic,
keyframe id, kind, length within the file, CRC-32 of the payload), so a record
damaged after the state was written fails the one read that touches it, naming
it, instead of failing the whole load. A full walk over the records
would add nothing the reads do not check, and would still miss damage that
comes later.

A node without a state keeps its blobs in an anonymous temporary file (on
disk, gone when closed); its first save copies it next to the state and
continues in the copy (:meth:`KeyframeStore.persist`).

Writing takes a named store over: the first append takes an exclusive
``flock`` (held until :meth:`KeyframeStore.release` or close), so two
processes never append to one file, and cuts the file back to the length its
state committed (a torn append, or records no state refers to). Opening only
to read takes no lock (a process inspecting a state never blocks the node
that goes on with it). Appends and reads are thread-safe (``pread`` /
``pwrite``, the end offset under a lock).
"""

from __future__ import annotations

import fcntl
import os
import re
import struct
import tempfile
import threading
import zlib
from pathlib import Path

from airloop_core.atomic import atomic_open, remove_stale_temporaries, unlink_if_unlocked

__all__ = ["FEATURES", "HEADER_BYTES", "KeyframeStore", "THUMBNAIL", "remove_unreferenced", "store_name"]

MAGIC = b"AIRLOOP-KFSTORE\n"
HEADER_BYTES = 32
_RECORD = struct.Struct("<4sQBxxxII")  # magic, keyframe id, kind, length, crc32
_RECORD_MAGIC = b"KFR1"
THUMBNAIL = 1
FEATURES = 2
_KINDS = (THUMBNAIL, FEATURES)
_SUFFIX = ".kfstore"
_COPY_CHUNK = 8 << 20


def store_name(state_path: str | os.PathLike, store_id: str) -> Path:
    """Where the store ``store_id`` of state file ``state_path`` lives."""
    p = Path(state_path)
    return p.with_name(f"{p.name}.{store_id}{_SUFFIX}")


def _pattern(state_path: Path) -> re.Pattern:
    return re.compile(re.escape(state_path.name) + r"\.([0-9a-f]{16})" + re.escape(_SUFFIX) + r"\Z")


def remove_unreferenced(state_path: str | os.PathLike, keep: str | None) -> list[Path]:
    """Delete the stores of ``state_path`` other than ``keep`` (a store id; None: all), and the
    temporaries dead writers left of them; a store another process holds open is kept.
    Returns the removed paths; never raises for a file it cannot remove."""
    target = Path(state_path)
    folder = target.parent if str(target.parent) else Path(".")
    pat = _pattern(target)
    tmp = re.compile(r"\." + re.escape(target.name) + r"\.([0-9a-f]{16})" + re.escape(_SUFFIX) + r"\.")
    removed: list[Path] = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    ids = set()
    for name in names:
        m = pat.match(name) or tmp.match(name)
        if m:
            ids.add(m.group(1))
    for sid in ids:
        path = store_name(target, sid)
        removed += remove_stale_temporaries(path)
        if sid == keep or not path.exists():
            continue
        if unlink_if_unlocked(path):  # a store a live node writes to is locked: kept
            removed.append(path)
    return removed


class KeyframeStore:
    """Append-only blob file (see module docstring). Build with :meth:`temporary`, :meth:`create` or :meth:`open`."""

    def __init__(self, fd: int, path: Path | None, store_id: str, end: int, locked: bool):
        self._fd = fd
        self.path = path  # None: anonymous temporary
        self.id = store_id
        self._end = end
        self._lock = threading.Lock()
        self._locked = locked  # holds the file's flock (an anonymous one needs none)
        self._wrote = locked  # has held it: bytes past _end are then another writer's, never to be cut
        self._closed = False

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _new_id() -> str:
        return os.urandom(8).hex()

    @staticmethod
    def _header(store_id: str) -> bytes:
        return MAGIC + bytes.fromhex(store_id) + bytes(8)

    @classmethod
    def temporary(cls, folder: str | os.PathLike | None = None) -> "KeyframeStore":
        """An anonymous store on disk (removed by the OS when closed or at exit)."""
        f = tempfile.TemporaryFile(dir=folder)
        fd = os.dup(f.fileno())
        f.close()
        sid = cls._new_id()
        os.pwrite(fd, cls._header(sid), 0)
        return cls(fd, None, sid, HEADER_BYTES, True)

    @staticmethod
    def _lock_file(fd: int, path: Path) -> None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ValueError(f"keyframe store {path} is in use: another node writes to it") from None

    @classmethod
    def create(cls, state_path: str | os.PathLike) -> "KeyframeStore":
        """A new, empty store for state file ``state_path`` (a fresh id, so a fresh name)."""
        sid = cls._new_id()
        path = store_name(state_path, sid)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        cls._lock_file(fd, path)
        os.pwrite(fd, cls._header(sid), 0)
        os.fsync(fd)
        return cls(fd, path, sid, HEADER_BYTES, True)

    @classmethod
    def open(cls, state_path: str | os.PathLike, store_id: str, length: int) -> "KeyframeStore":
        """The store ``store_id`` of state file ``state_path`` as its state committed it (``length``
        bytes; the first append cuts later bytes off: a torn append or records no state refers to).
        ValueError naming the file when it is missing, someone else's, or shorter than the state says."""
        if not re.fullmatch(r"[0-9a-f]{16}", str(store_id)):
            raise ValueError(f"state {state_path}: keyframe store id {store_id!r} is not 16 hex digits")
        path = store_name(state_path, store_id)
        try:
            fd = os.open(path, os.O_RDWR | os.O_NOFOLLOW)
        except FileNotFoundError:
            raise ValueError(f"state {state_path}: its keyframe store {path} is missing") from None
        st = os.fstat(fd)
        head = os.pread(fd, HEADER_BYTES, 0)
        if len(head) < HEADER_BYTES or head[:16] != MAGIC or head[16:24].hex() != store_id:
            os.close(fd)
            raise ValueError(f"{path} is not keyframe store {store_id} (bad header)")
        size = st.st_size
        if size < length or length < HEADER_BYTES:
            os.close(fd)
            raise ValueError(f"keyframe store {path} is truncated: {size} bytes, its state committed {length}")
        return cls(fd, path, store_id, int(length), False)

    # ------------------------------------------------------------------ blobs
    @property
    def length(self) -> int:
        """Bytes in the file (header included): the offset of the next record."""
        return self._end

    def append(self, kid: int, kind: int, payload: bytes) -> int:
        """Write one record; its offset (for :meth:`read`)."""
        if kind not in _KINDS:
            raise ValueError(f"blob kind must be one of {_KINDS}, got {kind!r}")
        payload = bytes(payload)
        rec = _RECORD.pack(_RECORD_MAGIC, int(kid), kind, len(payload), zlib.crc32(payload)) + payload
        with self._lock:
            self._claim()
            off = self._end
            n = os.pwrite(self._fd, rec, off)
            if n != len(rec):
                raise OSError(f"keyframe store {self.name}: short write ({n} of {len(rec)} bytes)")
            self._end = off + n
        return off

    def _claim(self) -> None:
        """Before the first write (under ``_lock``): the file's lock, and bytes past this store's end cut."""
        if self._locked:
            return
        self._lock_file(self._fd, self.path)
        if os.fstat(self._fd).st_size > self._end:
            if self._wrote:  # released, and another node appended since: its records must stay
                fcntl.flock(self._fd, fcntl.LOCK_UN)
                raise ValueError(f"keyframe store {self.path} was written by another node since this one released it")
            os.ftruncate(self._fd, self._end)
        self._locked = self._wrote = True

    def release(self) -> None:
        """Let another node write to the file (a later append takes it back if it can); reads go on."""
        with self._lock:
            if self._locked and self.path is not None and not self._closed:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
                self._locked = False

    def read(self, offset: int, kid: int, kind: int) -> bytes:
        """The payload of the record at ``offset``; ValueError unless it is keyframe ``kid``'s
        blob of ``kind``, whole and intact."""
        offset = int(offset)
        head = os.pread(self._fd, _RECORD.size, offset)
        if len(head) < _RECORD.size:
            raise ValueError(f"keyframe store {self.name}: no record at offset {offset} (file ends)")
        magic, k, kd, n, crc = _RECORD.unpack(head)
        if magic != _RECORD_MAGIC or k != int(kid) or kd != kind:
            raise ValueError(f"keyframe store {self.name}: offset {offset} is not keyframe {kid}'s blob of kind {kind}")
        data = os.pread(self._fd, n, offset + _RECORD.size)
        if len(data) != n or zlib.crc32(data) != crc:
            raise ValueError(f"keyframe store {self.name}: record of keyframe {kid} at {offset} is torn or corrupt")
        return data

    def sync(self) -> None:
        """Make everything appended so far durable."""
        os.fsync(self._fd)

    # ------------------------------------------------------------------ states
    def persist(self, state_path: str | os.PathLike, length: int) -> "KeyframeStore":
        """A durable store of ``state_path`` holding this one's first ``length`` bytes: this one (fsynced)
        when it already is ``state_path``'s, else a byte copy under a new id (offsets unchanged),
        written atomically. The caller records the returned store's id and ``length`` in the state."""
        if self.path is not None and self.path.parent.resolve() == Path(state_path).parent.resolve() \
                and self.path.name == store_name(state_path, self.id).name:
            self.sync()
            return self
        sid = self._new_id()
        path = store_name(state_path, sid)
        with atomic_open(path, "wb") as fh:
            fh.write(self._header(sid))
            off = HEADER_BYTES
            while off < length:
                chunk = os.pread(self._fd, min(_COPY_CHUNK, length - off), off)
                if not chunk:
                    raise ValueError(f"keyframe store {self.name} ends at {off}, expected {length} bytes")
                fh.write(chunk)
                off += len(chunk)
        fd = os.open(path, os.O_RDWR | os.O_NOFOLLOW)
        try:
            self._lock_file(fd, path)
        except ValueError:
            os.close(fd)
            raise
        return KeyframeStore(fd, path, sid, int(length), True)

    def catch_up(self, source: "KeyframeStore", start: int) -> None:
        """Append ``source``'s bytes from ``start`` on (what it got after a :meth:`persist` copy of it
        at ``start``), so this store continues where ``source`` is; the offsets stay valid."""
        if self._end != start:
            raise ValueError(f"keyframe store {self.name} has {self._end} bytes; catching up from {start} needs equal")
        off = start
        end = source.length
        with self._lock:
            self._claim()
            while off < end:
                chunk = os.pread(source._fd, min(_COPY_CHUNK, end - off), off)
                os.pwrite(self._fd, chunk, off)
                off += len(chunk)
            self._end = end

    @property
    def name(self) -> str:
        return str(self.path) if self.path is not None else "(temporary)"

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        os.close(self._fd)

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
