"""The learner in a process of its own (``training.mode`` process): training that does not wait for the node.

Why a process: a training step is Python driving torch, and in the node's process it competes for
the interpreter lock with the callbacks, retrieval, verification and re-embedding; the trainer
thread therefore yields while any of those has work queued (``training.mode`` thread), which
starves it when steps are long (trained backbone stages, frames stored) at a moving robot's
keyframe rate. In
a process of its own, at a lower CPU priority (``training.process_nice``) and with its own torch
thread count (``training.process_threads``), the learner takes the CPU the node leaves free and the
operating system, not a busy flag, keeps the node's work first.

The child is a fresh interpreter (``python -m airloop_ros.learner_process``, :func:`main`), not a
``multiprocessing`` spawn, which would re-import the node's main module (rclpy with it) in the
child and require every script that builds an engine to guard its main.

Split: the child (:func:`serve`) owns the :class:`~airloop_core.learner.LifelongLearner` --
optimiser, memory, regularisers -- and schedules its own steps: ``training.steps_per_keyframe`` per
keyframe pushed (the floor) and, beyond it, up to ``training.max_steps_per_s``. The node's process
keeps everything else and talks to it through :class:`LearnerProcess`:

- node -> learner, one socket pair (``multiprocessing.connection`` framing), in order: keyframes (trunk features or frames, as the memory stores
  them), memory operations (:mod:`airloop_ros.learner_ops`), requests (the learner's state for a
  save, a consolidation of N steps) and settings. A reader thread in the child empties the pipe
  at once, so a send never waits for a step.
- learner -> node: progress (version, losses, counters), replies, and snapshots: every
  ``training.snapshot_every_steps`` steps the model's floating-point tensors are copied into one
  of two slots of an anonymous shared buffer (:class:`SharedSlots`, a memfd that the node hands to
  each child it starts) that the node hands back once it has copied them, so weights never
  travel through the pipe and a slot is never overwritten while it is read.

Faults: a child that dies (killed, or an exception it reports before exiting) leaves the node
serving with the last snapshot; :class:`LearnerProcess` says why (``error``), and the trainer
restarts it with back-off from the restore point -- the state it was last started from, or a
fresh copy taken when the log is half full -- with the newest snapshot's weights, and replays the
keyframes and operations sent since (a bounded log, so what it loses is only what fell off the
log, counted as ``learner_keyframes_lost``); replayed keyframes are neither owed nor counted again.
"""

from __future__ import annotations

import collections
import mmap
import os
import socket
import subprocess
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection

import numpy as np
import torch

from .records import Snapshot

__all__ = ["LearnerProcess", "serve", "weight_layout"]

_HEADER = 64   # bytes before the slots in the shared buffer: the two slots' busy flags (int32)


class SharedSlots:
    """Two float32 weight slots and their busy flags in one anonymous shared buffer (a memfd).

    A memfd has no name in the file system: a crash of either process leaves nothing behind, and a
    restarted child maps the same buffer through the descriptor it inherits.
    """

    def __init__(self, n_floats: int, fd: int | None = None):
        size = _HEADER + 2 * 4 * max(1, n_floats)
        if fd is None:
            fd = os.memfd_create("airloop-learner-weights", os.MFD_CLOEXEC)
            os.ftruncate(fd, size)
        self.fd = fd
        self._map = mmap.mmap(fd, size)
        self.busy = torch.from_numpy(np.frombuffer(self._map, dtype=np.int32, count=2))
        self.slots = torch.from_numpy(np.frombuffer(self._map, dtype=np.float32, count=2 * max(1, n_floats),
                                                    offset=_HEADER).reshape(2, -1))


def weight_layout(model: torch.nn.Module) -> list[tuple[str, tuple, int]]:
    """(name, shape, offset) of the model's floating-point tensors in one flat float32 buffer."""
    out, off = [], 0
    for name, t in model.state_dict().items():
        if t.is_floating_point():
            out.append((name, tuple(t.shape), off))
            off += t.numel()
    return out


def _layout_size(layout) -> int:
    if not layout:
        return 0
    name, shape, off = layout[-1]
    return off + int(np.prod(shape, dtype=np.int64))


def _write_weights(model: torch.nn.Module, layout, slot: torch.Tensor) -> None:
    sd = model.state_dict()
    with torch.no_grad():
        for name, shape, off in layout:
            t = sd[name]
            slot[off:off + t.numel()].copy_(t.detach().reshape(-1))


def _read_weights(model: torch.nn.Module, layout, slot: torch.Tensor) -> None:
    sd = model.state_dict()
    with torch.no_grad():
        for name, shape, off in layout:
            t = sd[name]
            t.copy_(slot[off:off + t.numel()].view(shape))


# ================================================================ the child
class _Inbox:
    """The child's reader thread: empties the pipe into a deque as messages arrive."""

    def __init__(self, conn):
        self.conn = conn
        self.items: collections.deque = collections.deque()
        self.event = threading.Event()
        self.closed = False
        self.abort = threading.Event()  # a consolidation in progress stops at its next step
        threading.Thread(target=self._run, name="learner-inbox", daemon=True).start()

    def _run(self) -> None:
        try:
            while True:
                msg = self.conn.recv()
                if msg[0] == "abort":
                    self.abort.set()
                    continue
                self.items.append(msg)
                self.event.set()
        except (EOFError, OSError):
            self.closed = True   # the node is gone: the child ends too
            self.event.set()

    def wait(self, timeout: float) -> None:
        self.event.wait(timeout)
        self.event.clear()


def serve(conn, init_state: bytes, weights: bytes | None, params: dict, shared: SharedSlots,
          replay_until: int = 0) -> None:
    """The learner process's body (see module docstring); returns when the node closes the pipe or says stop.

    ``init_state`` and ``weights`` are :func:`~airloop_core.checkpoint.state_to_bytes` payloads (a
    learner state with its memory; ``{'model', 'version'}``): bytes, not pickled objects. Messages
    numbered up to ``replay_until`` are a restart's replay: applied, but neither owed nor counted again.
    """
    from airloop_core.checkpoint import state_from_bytes, state_to_bytes
    from airloop_core.learner import LifelongLearner

    from . import learner_ops
    from .learner_ops import STEP_COUNTERS
    from .learner_setup import labeler_from_params, model_cfg_from_params

    try:
        os.nice(int(params["training.process_nice"]))
    except OSError:
        pass  # not allowed to lower priority here: train at the node's
    torch.set_num_threads(int(params["training.process_threads"]))
    send_lock = threading.Lock()
    slots, slot_busy = shared.slots, shared.busy

    def send(msg) -> None:
        with send_lock:
            conn.send(msg)

    try:
        learner = LifelongLearner.from_state(state_from_bytes(init_state, "learner start state"),
                                             "learner process start",
                                             labeler=labeler_from_params(params),
                                             expect_model_cfg=model_cfg_from_params(params),
                                             device=params["model.device"])
        del init_state
        if weights is not None:
            w = state_from_bytes(weights, "learner start weights")
            learner.model.load_state_dict(w["model"], strict=True)
            learner.version = int(w["version"])
        layout = weight_layout(learner.model)
    except Exception:
        send(("fatal", traceback.format_exc()))
        return
    inbox = _Inbox(conn)
    per_keyframe = float(params["training.steps_per_keyframe"])
    enabled = bool(params["training.enabled"])
    extra_rate = float(params["training.max_steps_per_s"])
    every = int(params["training.snapshot_every_steps"])
    credit = 0.0
    owed_total = 0.0   # steps owed since the start (training.steps_per_keyframe per keyframe)
    counts: collections.Counter = collections.Counter()
    events: list = []
    last_snap = learner.version
    last_extra = 0.0
    last_progress = 0.0
    pending_snapshot = False
    last_losses: dict = {}
    seq = 0   # the last message taken from the inbox (the node numbers what it sends)

    def publish_snapshot() -> bool:
        nonlocal last_snap
        free = [i for i in range(slots.shape[0]) if int(slot_busy[i]) == 0]
        if not free:
            return False  # the node is still copying both: try after the next step
        i = free[0]
        _write_weights(learner.model, layout, slots[i])
        slot_busy[i] = 1
        last_snap = learner.version
        send(("snapshot", learner.version, i))
        return True

    def progress(force: bool = False) -> None:
        nonlocal last_progress, events
        now = time.monotonic()
        if not force and now - last_progress < 0.2 and not events:
            return
        last_progress = now
        send(("progress", {"version": learner.version, "env": learner.env_name if learner.env_active else None,
                           "memory_fill": len(learner.memory), "losses": dict(last_losses), "seq": seq,
                           "counts": dict(counts)}, events))
        events = []
        counts.clear()

    def run_step(kind: str) -> bool:
        nonlocal last_losses, pending_snapshot
        out = learner.step()
        if out is None:
            if kind == "owed":
                counts["train_steps_unservable"] += 1
            return False
        counts["train_steps"] += 1
        counts[STEP_COUNTERS[kind]] += 1
        last_losses = {k: float(v) for k, v in out.items()}
        if learner.version - last_snap >= every or pending_snapshot:
            pending_snapshot = not publish_snapshot()
        return True

    try:
        while True:
            while inbox.items:
                msg = inbox.items.popleft()
                kind, seq = msg[0], msg[1]
                if kind == "stop":
                    progress(force=True)
                    return
                if kind in ("push", "op") and seq <= replay_until:
                    learner_ops.apply(learner, "push" if kind == "push" else msg[2], msg[2] if kind == "push" else msg[3])
                    counts["learner_replayed"] += 1
                elif kind == "push":
                    events += learner_ops.apply(learner, "push", msg[2])
                    owed_before = owed_total
                    owed_total += per_keyframe
                    credit += per_keyframe
                    counts["train_steps_owed"] += int(owed_total + 1e-9) - int(owed_before + 1e-9)
                elif kind == "op":
                    events += learner_ops.apply(learner, msg[2], msg[3])
                elif kind == "state":
                    send(("reply", msg[2], state_to_bytes(learner.state_dict(include_memory=msg[3])), seq,
                          learner.version))
                elif kind == "consolidate":
                    inbox.abort.clear()
                    t0, done = time.monotonic(), 0
                    for _ in range(int(msg[3])):
                        if inbox.abort.is_set() or inbox.closed:
                            break
                        if not run_step("idle"):
                            break
                        done += 1
                        progress()
                    if learner.version != last_snap:
                        while not publish_snapshot() and not inbox.closed:
                            time.sleep(0.01)  # the node hands a slot back within one copy
                    progress(force=True)   # its counters reach the node before the reply
                    send(("reply", msg[2], {"steps": done, "model_version": learner.version,
                                            "seconds": time.monotonic() - t0}, seq))
                elif kind == "settings":
                    enabled = bool(msg[2].get("training.enabled", enabled))
                    extra_rate = float(msg[2].get("training.max_steps_per_s", extra_rate))
                else:
                    raise ValueError(f"unknown message {kind!r} from the node")
            if inbox.closed:
                return
            stepped = False
            if enabled and (credit >= 1.0 or per_keyframe == 0):
                credit = max(0.0, credit - 1.0)
                stepped = run_step("owed" if per_keyframe else "free")
            elif enabled and extra_rate > 0 and time.monotonic() - last_extra >= 1.0 / extra_rate:
                last_extra = time.monotonic()
                stepped = run_step("extra")
            elif pending_snapshot:
                pending_snapshot = not publish_snapshot()
            progress(force=bool(events))
            if not stepped and not inbox.items:
                inbox.wait(0.05 if (pending_snapshot or (enabled and extra_rate > 0)) else 0.5)
    except Exception:
        try:
            send(("fatal", traceback.format_exc()))
        except (OSError, EOFError):
            pass


# ================================================================ the node's side
class LearnerProcess:
    """The node's handle of one learner process and its restarts.

    ``start(state, weights)`` spawns a child from a learner state (``state_dict(include_memory=True)``)
    and, optionally, newer weights; :meth:`send` numbers a message and logs what a restart must
    replay; :meth:`poll` (the trainer thread) takes what the child sent: progress, replies and
    snapshots (built here from the shared slot, outside any callback). Views (``version``, ``env``,
    ``memory_fill``, ``last_losses``, ``error``, ``pid``) are single reads.
    """

    def __init__(self, params: dict, template: torch.nn.Module, log_size: int, on_events=None, on_snapshot=None):
        self.p = params
        self.on_events = on_events       # (counts, events) from each progress message
        self.on_snapshot = on_snapshot   # (Snapshot) for each new snapshot
        self.template = template   # eval-mode model the snapshots are copies of
        self.layout = weight_layout(template)
        n = _layout_size(self.layout)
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
        self._reply_cv = threading.Condition()
        self.version = 0
        self.env: str | None = None
        self.memory_fill = 0
        self.last_losses: dict = {}
        self.error: str | None = None
        self.lost = 0
        self.restore: tuple[bytes, bytes | None] | None = None
        self.restore_version = 0
        self._send_lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None and self.error is None

    # ---------------------------------------------------------------- life cycle
    def start(self, state: bytes, weights: bytes | None = None, replay: bool = False, version: int = 0,
              env: str | None = None) -> None:
        """Spawn a child from ``state`` (+ ``weights``; both as :func:`serve` takes them; ``version``
        and ``env`` what they hold, for the views until the child reports); with ``replay``, resend
        what the log holds (a restart)."""
        self.close()
        self.version, self.env = int(version), env
        self.traceback = None
        self.restore = (state, weights)
        self.shared.busy.zero_()
        child_params = {k: v for k, v in self.p.items() if isinstance(v, (bool, int, float, str))}
        parent, child = socket.socketpair()
        try:
            # a fresh interpreter: nothing of the node (ROS, DDS threads) is inherited or re-imported
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "airloop_ros.learner_process", str(child.fileno()), str(self.shared.fd),
                 str(self.n_floats)], pass_fds=(child.fileno(), self.shared.fd), stdin=subprocess.DEVNULL,
                env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)})  # imports as here
        finally:
            child.close()
        self.conn = Connection(parent.detach())
        # what the dead child had taken (its last progress) is replayed, not counted again; what it
        # never took (sent after, or while it was down) is new to the learner and counted as such
        replay_until = min(self._acked, self.log[-1][1]) if replay and self.log else 0
        try:
            self.conn.send(("init", state, weights, child_params, replay_until))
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
                elif kind == "reply" and int(msg[1]) in self._checkpoints:
                    self._checkpoints.discard(int(msg[1]))
                    upto = int(msg[3])
                    self.restore = (msg[2], None)
                    self.restore_version = int(msg[4])
                    while self.log and self.log[0][1] <= upto:
                        self.log.popleft()
                elif kind == "reply":
                    with self._reply_cv:
                        self._replies[int(msg[1])] = msg[2]
                        self._reply_cv.notify_all()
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
        _read_weights(model, self.layout, self.shared.slots[slot])
        self.shared.busy[slot] = 0
        return Snapshot(version, model)


def main(argv: list[str]) -> int:
    """``python -m airloop_ros.learner_process SOCKET_FD SLOTS_FD N_FLOATS`` (started by :class:`LearnerProcess`)."""
    conn = Connection(int(argv[0]))
    shared = SharedSlots(int(argv[2]), fd=int(argv[1]))
    try:
        msg = conn.recv()
    except (EOFError, OSError):
        return 1
    if msg[0] != "init":
        return 2
    serve(conn, msg[1], msg[2], msg[3], shared, replay_until=msg[4])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
