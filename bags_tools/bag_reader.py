"""Open a bag for reading: rosbags' AnyReader behind one error type, and MCAP CRC verification.

:func:`open_anyreader` is the one way this project opens a bag, ROS 1 or
ROS 2 (the ROS 1 converter uses it too); any failure to open or parse becomes
:class:`BagFormatError` (FileNotFoundError for a missing path).
:class:`BagReader` is the ROS 2 view the tools use (``inspect``, ``play``,
``read_frames``): connections, raw CDR messages in log-time order, Jazzy-typed
deserialisation. A ROS 1 ``.bag`` is refused there (its messages are not CDR;
convert it first), and a folder holding one ``.mcap`` but no metadata.yaml is
read from the MCAP file, which carries its own rosbag2 metadata.

:func:`verify_mcap` checks every CRC an MCAP file carries (each chunk, the
data section, the summary) with the independent ``mcap`` reader and names the
first bad record; files written without CRCs (zero fields) verify as "absent".
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Chunk, DataEnd, Footer
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from rosbags.highlevel import AnyReader

from bags_tools import typestore as ts

__all__ = [
    "BagFormatError",
    "BagReader",
    "Integrity",
    "open_anyreader",
    "open_reader",
    "verify_bag",
    "verify_mcap",
]


class BagFormatError(ValueError):
    """A bag that cannot be read: missing metadata, truncated or corrupt storage, a bad CRC."""


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:300]


def open_anyreader(path, what: str = "bag") -> AnyReader:
    """An opened AnyReader of one ROS 1 ``.bag`` file or one ROS 2 bag (folder or .mcap file)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} not found: {p}")
    reader = AnyReader([p], default_typestore=ts.jazzy())
    try:
        reader.open()
    # A damaged file surfaces as almost any exception inside the parsers
    # (AnyReaderError, ReaderError, struct.error, OverflowError, IndexError, ...).
    except Exception as e:  # noqa: BLE001 - all of them mean "corrupt"
        raise BagFormatError(f"cannot read {what} {p}: corrupt or truncated ({_one_line(e)})") from None
    return reader


@dataclass(frozen=True)
class Integrity:
    """What :func:`verify_mcap` checked: CRC-carrying chunks seen and whether any CRC was present."""

    file: str
    chunks: int
    crcs: bool

    def describe(self) -> str:
        if not self.crcs:
            return f"{self.file}: no CRCs recorded (written without them): not verified"
        return f"{self.file}: CRCs verified ({self.chunks} chunks, data section, summary)"


class _Counting:
    """A read-only stream that knows its offset (StreamReader reads exactly what it needs)."""

    def __init__(self, fh):
        self.fh, self.pos = fh, 0

    def read(self, n: int = -1) -> bytes:
        data = self.fh.read(n)
        self.pos += len(data)
        return data


def verify_mcap(path) -> Integrity:
    """Check every CRC of one MCAP file; BagFormatError naming the first bad record otherwise."""
    p = Path(path)
    size = p.stat().st_size
    chunks, crcs, index = 0, False, 0
    with p.open("rb") as fh:
        stream = _Counting(fh)
        reader = StreamReader(stream, emit_chunks=True, validate_crcs=True, record_size_limit=size)
        start = 8  # after the magic
        footer = None
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except CRCValidationError as e:  # DataEnd: the data section's CRC
                raise BagFormatError(f"corrupt MCAP {p}: data section CRC mismatch (record #{index}, "
                                     f"{type(e.record).__name__} at byte {start}): expected "
                                     f"{e.expected:#010x}, computed {e.actual:#010x}") from None
            except Exception as e:  # noqa: BLE001 - a damaged record fails in many ways (struct.error, ...)
                raise BagFormatError(f"corrupt or truncated MCAP {p}: unreadable record #{index} at byte {start}: "
                                     f"{_one_line(e) or type(e).__name__}") from None
            if isinstance(record, Chunk):
                if record.uncompressed_crc:
                    crcs = True
                    chunks += 1
                try:
                    breakup_chunk(record, validate_crc=True)
                except CRCValidationError as e:
                    raise BagFormatError(
                        f"corrupt MCAP {p}: chunk CRC mismatch in record #{index} (Chunk at byte {start}, "
                        f"messages logged {record.message_start_time}..{record.message_end_time} ns): "
                        f"expected {e.expected:#010x}, computed {e.actual:#010x}") from None
                except Exception as e:  # noqa: BLE001 - a chunk whose content does not parse
                    raise BagFormatError(f"corrupt or truncated MCAP {p}: unreadable chunk, record #{index} at byte "
                                         f"{start}: {_one_line(e)}") from None
            elif isinstance(record, DataEnd):
                crcs = crcs or record.data_section_crc != 0
            elif isinstance(record, Footer):
                footer = record
            index += 1
            start = stream.pos
    if footer is None:
        raise BagFormatError(f"corrupt or truncated MCAP {p}: no footer")
    if footer.summary_crc and footer.summary_start:
        crcs = True
        # The summary CRC covers the summary section and the footer up to its own CRC field.
        with p.open("rb") as fh:
            fh.seek(footer.summary_start)
            covered = fh.read(size - 8 - 4 - footer.summary_start)
        if zlib.crc32(covered) != footer.summary_crc:
            raise BagFormatError(f"corrupt MCAP {p}: summary section CRC mismatch (summary at byte "
                                 f"{footer.summary_start})")
    return Integrity(p.name, chunks, crcs)


def _storage_files(p: Path) -> list[Path]:
    if p.is_file():
        return [p]
    return sorted(p.glob("*.mcap"))


def verify_bag(path) -> list[Integrity]:
    """:func:`verify_mcap` on every MCAP file of a bag (folder or file); sqlite3 bags have none."""
    return [verify_mcap(f) for f in _storage_files(Path(path))]


class BagReader:
    """An open ROS 2 bag. Use as ``with open_reader(p) as (connections, messages):``.

    Attributes: ``path``, ``connections`` (rosbags Connection list, each with
    ``topic``, ``msgtype``, ``msgcount``, ``ext.offered_qos_profiles``),
    ``start_ns``/``end_ns``/``message_count`` from metadata, ``integrity`` (the
    :class:`Integrity` of each MCAP file when opened with ``verify=True``).
    ``messages(topics)`` yields ``(connection, log_time_ns, raw_cdr)`` in
    log-time order; ``deserialize(raw, msgtype)`` decodes CDR with the bag's types.
    """

    def __init__(self, bag_dir, *, verify: bool = False):
        self.path = Path(bag_dir)
        p = self.path
        if not p.exists():
            raise FileNotFoundError(f"bag not found: {p}")
        if p.is_file() and p.suffix == ".bag":
            raise BagFormatError(
                f"{p} is a ROS 1 bag; convert it first: airloop-bags convert ros1 {p} OUT"
            )
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            # A folder with a single .mcap but no metadata.yaml: the MCAP file carries
            # its own rosbag2 metadata, so read that file directly.
            mcaps = sorted(p.glob("*.mcap"))
            if len(mcaps) != 1:
                raise BagFormatError(f"not a rosbag2 folder: {p} has no metadata.yaml")
            p = mcaps[0]
        self.integrity = verify_bag(p) if verify else []
        self._reader = open_anyreader(p)
        self.connections = list(self._reader.connections)
        n = int(self._reader.message_count)
        self.message_count = n
        self.start_ns = int(self._reader.start_time) if n else 0
        self.end_ns = int(self._reader.end_time) if n else 0

    def topics(self) -> dict[str, str]:
        """topic -> message type."""
        return {c.topic: c.msgtype for c in self.connections}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[object, int, bytes]]:
        conns = self.connections
        if topics is not None:
            wanted = set(topics)
            conns = [c for c in conns if c.topic in wanted]
            if not conns:
                return
        try:
            yield from self._reader.messages(connections=conns)
        except Exception as e:  # noqa: BLE001 - see open_anyreader
            raise BagFormatError(f"corrupt or truncated bag {self.path}: {_one_line(e)}") from None

    def deserialize(self, raw, msgtype: str):
        try:
            return self._reader.deserialize(raw, msgtype)
        except Exception as e:  # noqa: BLE001 - any decoder failure means a damaged message
            raise BagFormatError(
                f"corrupt message of type {msgtype} in bag {self.path}: {_one_line(e)}"
            ) from None

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def __iter__(self):
        # Lets callers unpack ``connections, messages = open_reader(p)``.
        yield self.connections
        yield self.messages()


def open_reader(bag_dir, *, verify: bool = False) -> BagReader:
    """Open a rosbag2 folder (or its .mcap file); BagFormatError / FileNotFoundError on failure.

    ``verify=True`` first checks every MCAP CRC (:func:`verify_mcap`). The result
    is a context manager and unpacks to ``(connections, messages)``.
    """
    return BagReader(bag_dir, verify=verify)
