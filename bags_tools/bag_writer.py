"""Write one rosbag2 folder (metadata v9, MCAP storage) atomically, as ROS 2 Jazzy's rosbag2 would.

rosbags' :class:`~rosbags.rosbag2.Writer` does the bookkeeping (connections,
message definitions and RIHS01 type hashes from the Jazzy typestore, counts,
metadata.yaml); the MCAP file itself is written by the independent ``mcap``
package, because it computes what rosbags leaves zero: the CRC of every chunk,
of the data section and of the summary (verified on read by
:func:`bags_tools.bag_reader.verify_mcap`). Channels carry the metadata rosbag2
Jazzy writes (``offered_qos_profiles`` and ``topic_type_hash``) and the bag
says ``ros_distro: jazzy``.

A bag is written inside a hidden sibling ``.NAME.partial-XXXXXXXX`` and
renamed into place only once complete, so a failed or interrupted write never
leaves a complete-looking bag. The writer holds an ``fcntl`` lock on
``.writer.lock`` inside its partial folder while it works; the next write of
the same target removes the partial folders whose lock is free (their writer
died, e.g. by kill -9) and leaves those of live writers alone.
"""

from __future__ import annotations

import fcntl
import os
import re
import secrets
import shutil
from importlib.metadata import version
from pathlib import Path

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as _McapFileWriter
from rosbags.interfaces import (
    MessageDefinitionFormat,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer

from airloop_core.atomic import atomic_write_text
from bags_tools import typestore as ts

__all__ = [
    "LATCHED_QOS",
    "ROS_DISTRO",
    "BagWriter",
    "check_output",
    "is_bag_dir",
    "partial_dirs",
    "remove_stale_partials",
]

ROS_DISTRO = "jazzy"
LOCK_NAME = ".writer.lock"
_PARTIAL = ".{name}.partial-"
_SUFFIX = re.compile(r"[0-9a-f]{8}")  # secrets.token_hex(4)

# rosbag2's "infinite" duration, as it writes it for an unset deadline/lifespan/lease.
_INFINITE = QosTime(sec=2147483647, nsec=4294967295)
# What `airloop-bags play` offers for a latched topic (the environment): reliable,
# transient local, so a subscriber that joins late still gets the last value.
LATCHED_QOS = Qos(
    history=QosHistory.KEEP_LAST,
    depth=1,
    reliability=QosReliability.RELIABLE,
    durability=QosDurability.TRANSIENT_LOCAL,
    deadline=_INFINITE,
    lifespan=_INFINITE,
    liveliness=QosLiveliness.AUTOMATIC,
    liveliness_lease_duration=_INFINITE,
    avoid_ros_namespace_conventions=False,
)


def is_bag_dir(path) -> bool:
    """True when ``path`` is a rosbag2 folder (has a metadata.yaml)."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


def check_output(out_dir, overwrite: bool = False) -> Path:
    """Validate an output bag folder before any work is done.

    Existing output is refused unless ``overwrite``; even then only an empty
    folder or a rosbag2 folder is replaced (never an arbitrary directory/file).
    """
    out = Path(out_dir)
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise FileExistsError(f"output already exists: {out} (pass --overwrite to replace it)")
        if not out.is_dir() or not (is_bag_dir(out) or not any(out.iterdir())):
            raise FileExistsError(
                f"refusing to overwrite {out}: it is not a rosbag2 folder (no metadata.yaml)"
            )
    return out


# ------------------------------------------------------------ partial folders


def partial_dirs(out_dir) -> list[Path]:
    """The partial folders of target ``out_dir`` (this module's naming only; no symlinks)."""
    out = Path(out_dir)
    prefix = _PARTIAL.format(name=out.name)
    if not out.parent.is_dir():
        return []
    # Our suffix is exactly 8 hex digits: a longer name belongs to another target.
    return sorted(p for p in out.parent.iterdir()
                  if p.name.startswith(prefix) and _SUFFIX.fullmatch(p.name[len(prefix):])
                  and p.is_dir() and not p.is_symlink())


def remove_stale_partials(out_dir) -> list[Path]:
    """Delete the partial folders of ``out_dir`` that no live writer holds; returns those removed.

    A folder counts as stale only if it has our lock file and that lock can be
    taken: a live writer holds it, and a folder without one is left alone (not
    ours, or a writer between creating the folder and locking it).
    """
    removed = []
    for d in partial_dirs(out_dir):
        try:
            fd = os.open(d / LOCK_NAME, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue  # a live writer
        try:
            # Only the folder whose lock we hold (not one put under that name meanwhile);
            # removed while holding the lock, so no writer can take it in between.
            if os.path.samestat(os.fstat(fd), os.lstat(d / LOCK_NAME)):
                shutil.rmtree(d)
                removed.append(d)
        except OSError:
            pass
        finally:
            os.close(fd)
    return removed


def _locked_partial(out: Path) -> tuple[Path, int]:
    """A new partial folder of ``out`` and the fd of its held lock."""
    for _ in range(10):
        root = out.parent / (_PARTIAL.format(name=out.name) + secrets.token_hex(4))
        try:
            root.mkdir(mode=0o700)
        except FileExistsError:
            continue
        lock = root / LOCK_NAME
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            # Another writer's cleanup may have seen the lock file between its
            # creation and our flock, and removed the folder: then start again.
            if os.path.samestat(os.fstat(fd), os.stat(lock)):
                return root, fd
        except FileNotFoundError:
            pass
        os.close(fd)
    raise OSError(f"could not create a locked partial folder for {out}")


# ------------------------------------------------------------ MCAP storage


def _jazzy_metadata(text: str) -> str:
    """rosbags' serialized metadata with the distro that wrote it set to Jazzy."""
    info = yaml.safe_load(text)
    info["ros_distro"] = ROS_DISTRO
    return yaml.safe_dump(info, sort_keys=False).strip()


class _McapStorage:
    """rosbags storage plugin writing the MCAP file with the ``mcap`` package (CRCs on).

    Implements rosbags' storage-writer protocol: ``path``, ``add_msgtype``,
    ``add_connection``, ``write``, ``close`` and ``abort``.
    """

    def __init__(self, path: Path, compression) -> None:
        _ = compression  # rosbags' storage compression is not used by this project
        self.path = path / f"{path.name}.mcap"
        self._file = self.path.open("xb")
        self._mcap = _McapFileWriter(self._file, chunk_size=2**20, compression=CompressionType.NONE,
                                     enable_crcs=True, enable_data_crcs=True)
        self._mcap.start(profile="ros2", library=f"airloop bags_tools (mcap {version('mcap')})")
        self._schemas: dict[str, int] = {}
        self._channels: dict[int, int] = {}

    def add_msgtype(self, connection) -> None:
        fmt = "ros2msg" if connection.msgdef.format == MessageDefinitionFormat.MSG else "ros2idl"
        self._schemas[connection.msgtype] = self._mcap.register_schema(
            name=connection.msgtype, encoding=fmt, data=connection.msgdef.data.encode())

    def add_connection(self, connection, offered_qos_profiles: str) -> None:
        self._channels[connection.id] = self._mcap.register_channel(
            topic=connection.topic,
            message_encoding=connection.ext.serialization_format,
            schema_id=self._schemas[connection.msgtype],
            metadata={"offered_qos_profiles": offered_qos_profiles, "topic_type_hash": connection.digest},
        )

    def write(self, connection, timestamp: int, data) -> None:
        self._mcap.add_message(self._channels[connection.id], log_time=timestamp, data=bytes(data),
                               publish_time=timestamp)

    def close(self, version: int, metadata: str) -> None:
        _ = version
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": _jazzy_metadata(metadata)})
        self._mcap.finish()
        self._file.close()

    def abort(self) -> None:
        self._file.close()


class _Rosbag2Writer(Writer):
    STORAGE_PLUGINS = {StoragePlugin.MCAP: _McapStorage}


# ------------------------------------------------------------ writer


class BagWriter:
    """Context manager writing one rosbag2/MCAP bag atomically.

    ``with BagWriter(out) as w: w.write(topic, msgtype, ns, msg)``. On a clean
    exit the bag is closed and renamed to ``out``; on any exception (including
    KeyboardInterrupt) the partial folder is deleted and ``out`` is untouched.
    ``qos`` maps topics to the offered QoS profile recorded for them (e.g.
    :data:`LATCHED_QOS`); other topics record none, as before.
    """

    def __init__(self, out_dir, *, overwrite: bool = False, qos: dict | None = None):
        self.out_dir = check_output(out_dir, overwrite)
        self.overwrite = overwrite
        self.qos = dict(qos or {})
        self.counts: dict[str, int] = {}
        self._conns: dict[str, object] = {}
        self._tmp_root: Path | None = None
        self._lock_fd: int | None = None
        self._writer: Writer | None = None

    def __enter__(self) -> BagWriter:
        parent = self.out_dir.parent
        parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(self.out_dir)
        self._tmp_root, self._lock_fd = _locked_partial(self.out_dir)
        try:
            # The bag folder inside the partial root already has its final name,
            # because rosbags names the .mcap file (and metadata's file list) after it.
            self._writer = _Rosbag2Writer(self._tmp_root / self.out_dir.name, version=9,
                                          storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except BaseException:
            self._release()
            raise
        return self

    def connection(self, topic: str, msgtype: str):
        conn = self._conns.get(topic)
        if conn is None:
            qos = self.qos.get(topic)
            conn = self._writer.add_connection(topic, msgtype, typestore=ts.jazzy(),
                                               offered_qos_profiles=[qos] if qos is not None else ())
            self._conns[topic] = conn
            self.counts[topic] = 0
        elif conn.msgtype != msgtype:
            raise ValueError(f"topic {topic} already carries {conn.msgtype}, cannot write {msgtype}")
        return conn

    def write(self, topic: str, msgtype: str, ns: int, msg) -> None:
        """Serialise ``msg`` (a Jazzy typestore object) to CDR and write it at log time ``ns``."""
        self.connection(topic, msgtype)  # type clash -> ValueError before serialising
        self.write_cdr(topic, msgtype, ns, ts.jazzy().serialize_cdr(msg, msgtype))

    def write_cdr(self, topic: str, msgtype: str, ns: int, data) -> None:
        """Write already serialised CDR bytes of a Jazzy ``msgtype``."""
        conn = self.connection(topic, msgtype)
        self._writer.write(conn, int(ns), data)
        self.counts[topic] += 1

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._writer.close()
                self._writer = None
                self._finish_metadata()
                self._install()
            else:
                self._writer.abort()
                self._writer = None
        finally:
            self._release()
        return False

    def _release(self) -> None:
        if self._tmp_root is not None and self._tmp_root.exists():
            shutil.rmtree(self._tmp_root, ignore_errors=True)
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def _finish_metadata(self) -> None:
        path = self._tmp_root / self.out_dir.name / "metadata.yaml"
        meta = yaml.safe_load(path.read_text())
        meta["rosbag2_bagfile_information"]["ros_distro"] = ROS_DISTRO
        atomic_write_text(path, yaml.safe_dump(meta, sort_keys=False))

    def _install(self) -> None:
        new = self._tmp_root / self.out_dir.name
        if self.out_dir.exists():
            # Re-check: something may have appeared while we were writing.
            check_output(self.out_dir, self.overwrite)
            old = self._tmp_root / ".replaced"
            os.rename(self.out_dir, old)
            try:
                os.rename(new, self.out_dir)
            except BaseException:
                os.rename(old, self.out_dir)
                raise
        else:
            os.rename(new, self.out_dir)
