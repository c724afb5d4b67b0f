"""Large payloads (a learner state with its memory, weights) between the node and its learner process,
as a stream of raw frames on the pipe instead of one pickled message.

Why: ``Connection.send`` pickles its message, so a state inside a message is copied whole into the
pickle on the sending side and again out of it on the receiving side, on top of the serialised
payload itself; a save, a restore point or a restart then took two to three times the state's size
in transient RAM in each process. Here the sender streams ``torch.save``'s output as frames
(``send_bytes``, no pickle): small writes gathered up to :data:`CHUNK` bytes, a tensor's storage of
that size or more as a frame by itself, and an empty frame at the end; the receiver
writes the frames into a file-like sink as they come: a ``BytesIO`` in the learner (its start
state), an unlinked temporary file in the node (its restore point and a state for a save: on disk,
not in the node's RAM, and gone with the process whatever way it ends).

A stream always follows a small pickled header message on the same pipe, both sent under the
sender's send lock, so no other message can come between them.
"""

from __future__ import annotations

import tempfile

from airloop_core.checkpoint import write_payload

__all__ = ["CHUNK", "FrameWriter", "receive", "receive_spooled", "send_file", "send_payload", "send_state",
           "spool"]

CHUNK = 4 << 20   # bytes per frame: large enough that framing costs nothing, small next to a state


class FrameWriter:
    """A write-only file-like object whose bytes go out as ``send_bytes`` frames; :meth:`close` ends the stream."""

    def __init__(self, conn):
        self.conn = conn
        self.buf = bytearray()

    def write(self, data) -> int:
        n = memoryview(data).nbytes
        if n == 0:
            return 0   # an empty frame ends the stream: never send one mid-way
        if len(self.buf) + n > CHUNK:
            self._send_buffered()
        if n >= CHUNK:
            self.conn.send_bytes(data)   # a tensor's storage: straight out, no copy into the buffer
        else:
            self.buf += data
        return n

    def flush(self) -> None:
        pass   # frames leave when full or at close: torch.save flushes once at its end

    def _send_buffered(self) -> None:
        if self.buf:
            self.conn.send_bytes(self.buf)
            self.buf = bytearray()

    def close(self) -> None:
        self._send_buffered()
        self.conn.send_bytes(b"")


def send_state(conn, state: dict) -> None:
    """Stream ``state`` as a checkpoint payload (``state_from_bytes`` reads what :func:`receive` wrote)."""
    w = FrameWriter(conn)
    write_payload(state, w)
    w.close()


def send_payload(conn, data) -> None:
    """Stream a payload held in memory (``bytes`` or any buffer)."""
    w = FrameWriter(conn)
    view = memoryview(data).cast("B")
    for i in range(0, view.nbytes, CHUNK):
        w.write(view[i:i + CHUNK])
    w.close()


def send_file(conn, fh) -> None:
    """Stream a payload held in the binary file ``fh`` (from its start)."""
    fh.seek(0)
    w = FrameWriter(conn)
    while True:
        block = fh.read(CHUNK)
        if not block:
            break
        w.write(block)
    w.close()


def receive(conn, sink) -> int:
    """Write one stream's frames into ``sink`` until its empty end frame; the bytes received.

    EOFError / OSError when the sender goes away mid-stream (what is in ``sink`` is then incomplete).
    """
    total = 0
    while True:
        frame = conn.recv_bytes()
        if not frame:
            return total
        sink.write(frame)
        total += len(frame)


def spool():
    """An unlinked temporary file for a payload kept for later (``tempfile.TemporaryFile``: nothing is left
    on disk after any kind of exit)."""
    return tempfile.TemporaryFile(prefix="airloop-learner-")


def receive_spooled(conn):
    """One stream into a new :func:`spool` file, returned only when complete (closed, and the error
    raised, when the sender goes away mid-stream)."""
    fh = spool()
    try:
        receive(conn, fh)
    except BaseException:
        fh.close()
        raise
    return fh
