"""The learner in a process of its own (``training.mode`` process): training that does not wait for the node.

Why a process: a training step is Python driving torch, and in the node's process it competes for
the interpreter lock with the callbacks, retrieval, verification and re-embedding; the trainer
thread therefore yields while any of those has work queued (``training.mode`` thread), which
starves it when steps are long (trained backbone stages, frames stored) at a moving robot's
keyframe rate. In
a process of its own, at a lower CPU priority (``training.process_nice``) and with its own torch
thread count (``training.process_threads``), the learner takes the CPU the node leaves free and the
operating system, not a busy flag, keeps the node's work first.

The child is a fresh interpreter (``python -m airloop_ros.pipeline.training.learner_child``, :mod:`airloop_ros.pipeline.training.learner_child`), not a
``multiprocessing`` spawn, which would re-import the node's main module (rclpy with it) in the
child and require every script that builds an engine to guard its main.

Split: the child (:func:`airloop_ros.pipeline.training.learner_child.serve`) owns the :class:`~airloop_core.learner.LifelongLearner` --
optimiser, memory, regularisers -- and schedules its own steps: ``training.steps_per_keyframe`` per
keyframe pushed (the floor) and, beyond it, up to ``training.max_steps_per_s``. The node's process
keeps everything else and talks to it through :class:`LearnerProcess`:

- node -> learner, one socket pair (``multiprocessing.connection`` framing), in order: keyframes (trunk features or frames, as the memory stores
  them), memory operations (:mod:`airloop_ros.pipeline.training.learner_ops`), requests (the learner's state for a
  save, a consolidation of N steps). A reader thread in the child empties the pipe
  at once, so a send never waits for a step.
- large payloads (the start state, a restore point, a state for a save) travel as frame streams
  after a small header (:mod:`airloop_ros.pipeline.training.payload_stream`), not inside a pickled
  message; the node keeps its restore point in an unlinked temporary file, not in its RAM.
- learner -> node: progress (version, losses, counters), replies, and snapshots: every
  ``training.snapshot_every_steps`` steps the model's floating-point tensors are copied into one
  of two slots of an anonymous shared buffer (:mod:`airloop_ros.pipeline.training.weight_slots`, a memfd that the node hands to
  each child it starts) that the node hands back once it has copied them, so weights never
  travel through the pipe and a slot is never overwritten while it is read.

Faults: a child that dies (killed, or an exception it reports before exiting) leaves the node
serving with the last snapshot; :class:`LearnerProcess` says why (``error``), and the trainer
restarts it with back-off from the restore point -- the state it was last started from, or a
fresh copy taken when the log is half full -- with the newest snapshot's weights, and replays the
keyframes and operations sent since (a bounded log, so what it loses is only what fell off the
log, counted as ``learner_keyframes_lost``); replayed keyframes are neither owed nor counted again,
and the steps the dead child still owed (the step credit of its last progress message) are owed by
the next one.
"""

from __future__ import annotations

import collections
import os
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection

import torch

from airloop_ros.pipeline.records import Snapshot
from airloop_ros.pipeline.training.payload_stream import receive_spooled, send_file, send_payload
from airloop_ros.settings import NodeConfig
from airloop_ros.pipeline.training.weight_slots import SharedSlots, layout_size, read_weights, weight_layout

__all__ = ["LearnerProcess"]


class LearnerProcess:
    """The node's handle of one learner process and its restarts.

    ``start(state, weights)`` spawns a child from a learner state (``state_dict(include_memory=True)``)
    and, optionally, newer weights; :meth:`send` numbers a message and logs what a restart must
    replay; :meth:`poll` (the trainer thread) takes what the child sent: progress, replies and
    snapshots (built here from the shared slot, outside any callback). Views (``version``, ``env``,
    ``memory_fill``, ``last_losses``, ``error``, ``pid``) are single reads.
    """

    def __init__(self, config: NodeConfig, template: torch.nn.Module, log_size: int, on_events=None,
                 on_snapshot=None):
        self.config = config   # the child gets its flat form (to_params) and builds its learner from it
        self.on_events = on_events       # (counts, events) from each progress message; a dropped late reply counts there too
        self.on_snapshot = on_snapshot   # (Snapshot) for each new snapshot
        self.template = template   # eval-mode model the snapshots are copies of
        self.layout = weight_layout(template)
        n = layout_size(self.layout)
        self.n_floats = n
        self.shared = SharedSlots(n)
        # what a restart replays onto the restore point: keyframes and memory operations sent since
        self.log: collections.deque = collections.deque(maxlen=log_size)
        self._checkpoints: set[int] = set()   # pending requests for a new restore point
        self.proc = None
        self.conn = None
        self._seq = 0
        self._acked = 0
        self._replies: dict[int, object] = {}
        self._waiting: set[int] = set()   # requests whose caller still waits: a late reply is dropped
        self._reply_cv = threading.Condition()
        self.version = 0
        self.env: str | None = None
        self.memory_fill = 0
        self.last_losses: dict = {}
        self.error: str | None = None
        self.lost = 0
        self.carry = (0.0, 0.0)   # the step credit and owed phase the child last reported: what a restart carries
        self.restore = None   # the learner state a restart starts from, a spooled file (weights: the node's newest)
        self.traceback: str | None = None
        self.restore_version = 0
        self._send_lock = threading.Lock()

    @property
    def credit(self) -> float:
        """The steps the child owed at its last report."""
        return self.carry[0]

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    # ---------------------------------------------------------------- life cycle
    def start(self, state, weights: bytes | None = None, replay: bool = False, version: int = 0,
              env: str | None = None) -> None:
        """Spawn a child from ``state`` (a binary file holding a learner state with its memory, as
        :func:`~airloop_ros.pipeline.training.payload_stream.spool` makes; it becomes the restore point)
        + ``weights`` (a :func:`~airloop_core.checkpoint.state_to_bytes` payload of ``{'model', 'version'}``;
        ``version`` and ``env`` what they hold, for the views until the child reports); with ``replay``,
        resend what the log holds (a restart)."""
        self.close()
        if not replay:
            self.carry = (0.0, 0.0)   # a new learner (the node's start, a load) owes nothing yet
        self.version, self.env = int(version), env
        self.traceback = None
        self._set_restore(state)
        self.shared.busy.zero_()
        child_params = {k: v for k, v in self.config.to_params().items() if isinstance(v, (bool, int, float, str))}
        parent, child = socket.socketpair()
        try:
            # a fresh interpreter: nothing of the node (ROS, DDS threads) is inherited or re-imported
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "airloop_ros.pipeline.training.learner_child", str(child.fileno()), str(self.shared.fd),
                 str(self.n_floats)], pass_fds=(child.fileno(), self.shared.fd), stdin=subprocess.DEVNULL,
                env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)})  # imports as here
        finally:
            child.close()
        self.conn = Connection(parent.detach())
        # what the dead child had taken (its last progress) is replayed, not counted again; what it
        # never took (sent after, or while it was down) is new to the learner and counted as such
        replay_until = min(self._acked, self.log[-1][1]) if replay and self.log else 0
        try:
            with self._send_lock:
                self.conn.send(("init", child_params, replay_until, weights is not None, self.carry))
                send_file(self.conn, state)
                if weights is not None:
                    send_payload(self.conn, weights)
        except OSError:
            try:
                code = self.proc.wait(5)
            except subprocess.TimeoutExpired:
                code = None
            self.error = f"learner process failed to start (exit code {code})"
            return
        self.error = None
        self._checkpoints.clear()
        if replay:
            try:
                for msg in list(self.log):
                    self._raw_send(msg)
            except OSError:
                pass   # died again while replaying: poll() notes it, the trainer restarts it later
        else:
            self.log.clear()

    def close(self, timeout: float = 10.0) -> None:
        proc, conn = self.proc, self.conn
        self.proc = self.conn = None
        if conn is not None:
            try:
                self._raw_send(("stop", self._next_seq()), conn)
            except (OSError, EOFError, BrokenPipeError):
                pass
        if proc is not None:
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        if conn is not None:
            conn.close()
        with self._reply_cv:
            self._reply_cv.notify_all()

    def release(self) -> None:
        """:meth:`close`, and the shared buffer freed (the handle is done with)."""
        self.close()
        shared, self.shared = self.shared, None
        if shared is not None:
            os.close(shared.fd)   # the mapping goes with its last view
        self._set_restore(None)

    def _set_restore(self, fh) -> None:
        old, self.restore = self.restore, fh
        if old is not None and old is not fh:
            old.close()

    # ---------------------------------------------------------------- node -> learner
    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _raw_send(self, msg, conn=None) -> None:
        conn = conn or self.conn
        if conn is None:
            raise BrokenPipeError("no learner process")
        with self._send_lock:
            conn.send(msg)

    def send(self, kind: str, *args, logged: bool = True) -> int:
        """Number and send one message; keyframes and memory operations are logged for a restart.

        A dead child only fails the send here (the message stays in the log); the trainer restarts it.
        """
        msg = (kind, self._next_seq()) + args
        if logged:
            if len(self.log) == self.log.maxlen and self.log[0][0] == "push":
                self.lost += 1  # the oldest logged keyframe can no longer be replayed after a restart
            self.log.append(msg)
        try:
            self._raw_send(msg)
        except (OSError, EOFError, BrokenPipeError):
            return msg[1]
        if logged and len(self.log) * 2 >= self.log.maxlen and not self._checkpoints:
            self.checkpoint()
        return msg[1]

    def checkpoint(self) -> None:
        """Ask for a new restore point (the learner's state with its memory); the log is cut there."""
        seq = self._next_seq()
        self._checkpoints.add(seq)
        try:
            self._raw_send(("state", seq, seq, True))
        except (OSError, EOFError, BrokenPipeError):
            self._checkpoints.discard(seq)

    def request(self, kind: str, *args, timeout: float, interrupt=None):
        """Send a request and wait for its reply; RuntimeError when the child dies or does not answer.

        ``interrupt()`` True while waiting sends ``abort`` once (a consolidation ends at its next step).
        """
        seq = self._next_seq()
        with self._reply_cv:
            self._waiting.add(seq)
        try:
            try:
                self._raw_send((kind, seq, seq) + args)
            except (OSError, EOFError) as exc:
                raise RuntimeError(f"learner process down: {exc}") from None
            deadline = time.monotonic() + timeout
            aborted = False
            while True:
                self.poll()
                if interrupt is not None and not aborted and interrupt():
                    self.abort()
                    aborted = True
                with self._reply_cv:
                    if seq in self._replies:
                        return self._replies.pop(seq)
                if self.error is not None or not (self.proc and self.proc.poll() is None):
                    raise RuntimeError(f"learner process down: {self.error or 'exited'}")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"learner process did not answer {kind!r} within {timeout:.0f} s")
                time.sleep(0.005)
        finally:
            with self._reply_cv:
                self._waiting.discard(seq)

    def _deliver(self, seq: int, reply) -> None:
        """Hand a reply to the request waiting for it; one nobody waits for any more (its request
        timed out or failed) is dropped, and a spooled state closed: its disk space freed at once."""
        with self._reply_cv:
            if seq in self._waiting:
                self._replies[seq] = reply
                self._reply_cv.notify_all()
                return
        if hasattr(reply, "close"):
            reply.close()
        if self.on_events is not None:
            self.on_events({"learner_late_replies": 1}, [])

    def abort(self) -> None:
        try:
            self._raw_send(("abort", 0))
        except (OSError, EOFError, BrokenPipeError):
            pass

    # ---------------------------------------------------------------- learner -> node
    def poll(self) -> None:
        """Take everything the child sent; the child's death is noted in ``error``."""
        on_events, on_snapshot = self.on_events, self.on_snapshot
        conn = self.conn
        if conn is None:
            return
        try:
            while conn.poll():
                msg = conn.recv()
                kind = msg[0]
                if kind == "progress":
                    info, events = msg[1], msg[2]
                    self.version, self.env = int(info["version"]), info["env"]
                    # the newest message any child took: a restarted child reports its replay's too
                    self.memory_fill, self._acked = int(info["memory_fill"]), max(self._acked, int(info["seq"]))
                    self.carry = tuple(float(x) for x in info["carry"])
                    if info["losses"]:
                        self.last_losses = info["losses"]
                    if on_events is not None:
                        on_events(info["counts"], events)
                elif kind == "snapshot":
                    version, slot = int(msg[1]), int(msg[2])
                    snap = self._take(version, slot)
                    self.version = max(self.version, version)
                    if on_snapshot is not None:
                        on_snapshot(snap)
                elif kind == "state" and int(msg[1]) in self._checkpoints:
                    # a new restore point: complete on disk before it replaces the old one
                    self._checkpoints.discard(int(msg[1]))
                    self._set_restore(receive_spooled(conn))
                    upto = int(msg[2])
                    self.restore_version = int(msg[3])
                    while self.log and self.log[0][1] <= upto:
                        self.log.popleft()
                elif kind == "state":   # a requested state (a save): its payload spooled to disk, read back
                    # read back once as the save's tensors (one copy in RAM, not two)
                    self._deliver(int(msg[1]), receive_spooled(conn))
                elif kind == "reply":
                    self._deliver(int(msg[1]), msg[2])
                elif kind == "fatal":
                    self.error = msg[1].strip().splitlines()[-1] if msg[1].strip() else "learner failed"
                    self.traceback = msg[1]
        except (EOFError, OSError):
            pass
        if self.error is None and self.proc is not None and self.proc.poll() is not None:
            code = self.proc.returncode
            self.error = (f"learner process killed by signal {-code}" if code is not None and code < 0
                          else f"learner process exited with code {code}")

    def _take(self, version: int, slot: int) -> Snapshot:
        import copy
        model = copy.deepcopy(self.template)
        read_weights(model, self.layout, self.shared.slots[slot])
        self.shared.busy[slot] = 0
        return Snapshot(version, model)
