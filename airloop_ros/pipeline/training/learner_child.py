"""The learner process's body: ``python -m airloop_ros.pipeline.training.learner_child SOCKET_FD SLOTS_FD N_FLOATS``.

Started by :class:`airloop_ros.pipeline.training.learner_process.LearnerProcess` (see there for the protocol). The
child owns the :class:`~airloop_core.learner.LifelongLearner`; :func:`serve` applies what the node
sends, in order, and schedules the steps: ``training.steps_per_keyframe`` per keyframe (the floor)
and up to ``training.max_steps_per_s`` beyond it. A reader thread (:class:`_Inbox`) empties the
socket as messages arrive, so the node's sends never wait for a step. It imports torch and the
learner only: nothing of ROS.
"""

from __future__ import annotations

import collections
import io
import os
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection

import torch

from airloop_ros.pipeline.training.payload_stream import receive
from airloop_ros.pipeline.training.weight_slots import SharedSlots, weight_layout, write_weights

__all__ = ["main", "serve"]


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


def serve(conn, init_state: list, weights, params: dict, shared: SharedSlots,
          replay_until: int = 0, carry: tuple = (0.0, 0.0)) -> None:
    """The learner process's body (see module docstring); returns when the node closes the pipe or says stop.

    ``init_state`` (a one-item list, emptied here so that the payload is freed once the learner is
    built) and ``weights`` are :func:`~airloop_core.checkpoint.state_to_bytes` payloads (a
    learner state with its memory; ``{'model', 'version'}``), as bytes or in a binary file (what
    :func:`main` received as streams), not pickled objects. Messages
    numbered up to ``replay_until`` are a restart's replay: applied, but neither owed nor counted again;
    ``carry`` is the step credit and owed phase the dead predecessor last reported (its owed steps are
    paid here: :mod:`.schedule`).
    """
    from airloop_core.checkpoint import state_from_bytes
    from airloop_core.learner import LifelongLearner
    from airloop_ros.settings import LabelsConfig, ModelConfig, TrainingConfig
    from airloop_ros.pipeline.training import learner_ops
    from airloop_ros.pipeline.training.learner_ops import STEP_COUNTERS
    from airloop_ros.pipeline.training.learner_setup import labeler, model_cfg
    from airloop_ros.pipeline.training.payload_stream import send_state
    from airloop_ros.pipeline.training.schedule import StepSchedule, max_debt

    # the node's flat parameters (LearnerProcess sends them): the sections this process reads
    training, model = TrainingConfig.from_params(params), ModelConfig.from_params(params)

    try:
        os.nice(int(training.process_nice))
    except OSError:
        pass  # not allowed to lower priority here: train at the node's
    torch.set_num_threads(int(training.process_threads))
    send_lock = threading.Lock()
    slots, slot_busy = shared.slots, shared.busy

    def send(msg) -> None:
        with send_lock:
            conn.send(msg)

    try:
        learner = LifelongLearner.from_state(state_from_bytes(init_state.pop(), "learner start state"),
                                             "learner process start",
                                             labeler=labeler(LabelsConfig.from_params(params)),
                                             expect_model_cfg=model_cfg(model), device=model.device)
        if weights is not None:
            w = state_from_bytes(weights, "learner start weights")
            learner.model.load_state_dict(w["model"], strict=True)
            learner.version = int(w["version"])
        layout = weight_layout(learner.model)
    except Exception:
        send(("fatal", traceback.format_exc()))
        return
    inbox = _Inbox(conn)
    per_keyframe = float(training.steps_per_keyframe)
    enabled = bool(training.enabled)
    extra_rate = float(training.max_steps_per_s)
    every = int(training.snapshot_every_steps)
    schedule = StepSchedule(per_keyframe, max_debt(per_keyframe, training.min_frames), *carry)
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
        write_weights(learner.model, layout, slots[i])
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
                           "carry": (schedule.credit, schedule.phase), "counts": dict(counts)}, events))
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
                    schedule.memory_changed()   # a carried step that found the memory empty may be served now
                elif kind == "push":
                    events += learner_ops.apply(learner, "push", msg[2])
                    counts["train_steps_owed"] += schedule.owe()
                elif kind == "op":
                    events += learner_ops.apply(learner, msg[2], msg[3])
                    schedule.memory_changed()
                elif kind == "hold":   # a deactivated node: no step until released
                    enabled = bool(training.enabled) and not msg[2]
                elif kind == "state":   # a header, then the state as a stream (no copy in a pickle)
                    with send_lock:
                        conn.send(("state", msg[2], seq, learner.version))
                        send_state(conn, learner.state_dict(include_memory=msg[3]))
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
                else:
                    raise ValueError(f"unknown message {kind!r} from the node")
            if inbox.closed:
                return
            stepped = False
            if enabled and schedule.due:
                stepped = run_step("owed" if per_keyframe else "free")
                forgiven = schedule.ran(stepped)   # unserved: its credit waits for the next keyframe
                if forgiven:
                    counts["train_steps_forgiven"] += forgiven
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


def main(argv: list[str]) -> int:
    """``python -m airloop_ros.pipeline.training.learner_child SOCKET_FD SLOTS_FD N_FLOATS`` (started by ``LearnerProcess``)."""
    conn = Connection(int(argv[0]))
    shared = SharedSlots(int(argv[2]), fd=int(argv[1]))
    try:
        msg = conn.recv()
        if msg[0] != "init":
            return 2
        params, replay_until, has_weights, carry = msg[1], msg[2], msg[3], msg[4]
        state, weights = io.BytesIO(), io.BytesIO() if has_weights else None
        receive(conn, state)
        if weights is not None:
            receive(conn, weights)
    except (EOFError, OSError):
        return 1
    holder = [state]
    del state   # the start state lives in ``holder`` only, which serve() empties
    serve(conn, holder, weights, params, shared, replay_until=replay_until, carry=carry)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
