"""The trainer thread: owns the learner (or the learner process); memory, steps, snapshots, commands, autosave.

Each round: run the queued commands (save / load and memory operations, called from other threads
through :meth:`Trainer.call` / :meth:`Trainer.apply`), move the worker's keyframes into the
learner's memory (starting the keyframe's environment there first when it is a new one, which
consolidates the previous environment), autosave when due, consolidate when the robot has been
idle, and train.

Two modes (``training.mode``):

- thread: the :class:`~airloop_core.learner.LifelongLearner` lives here and ``step()`` runs on
  this thread, ``training.steps_per_keyframe`` per keyframe stored, but never while retrieval or
  verification has work queued (they share the interpreter). An exception in ``step()`` stops
  training (``training_error``); a successful load restarts it.
- process: the learner runs in a child process (:mod:`airloop_ros.pipeline.training.learner_process`), which
  schedules its own steps; this thread sends it keyframes and memory operations, takes its
  progress and snapshots, and restarts it with back-off when it dies (``learner_down`` says why
  meanwhile; retrieval goes on with the last snapshot).

Every ``training.snapshot_every_steps`` steps the weights become a new inference
:class:`~airloop_ros.pipeline.records.Snapshot` (:attr:`Trainer.latest`) and the re-embedder is woken.
Consolidation (:meth:`Trainer.consolidate`: ``training.idle_after_s`` without an image, the
``~/consolidate`` service, or ``airloop-train`` offline) runs up to N steps on the memory, moves
the database to the new model and saves the state.

State, under the one condition ``wake`` (its lock guards the command list; waiting on it is how
the thread idles): the learner, the newest snapshot, the error and last losses, the autosave
bookkeeping. Only this thread changes them once started (a load runs here too), so other threads
read them without the lock, as single reference reads. Save, load and autosave are
:mod:`airloop_ros.pipeline.training.trainer_state`'s (a mixin); the state file's format and paths are
:mod:`airloop_ros.pipeline.training.state_file`'s.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import threading
import time
import traceback
from typing import Callable

import numpy as np

from airloop_core.atomic import remove_stale_temporaries
from airloop_core.checkpoint import state_to_bytes, write_payload
from airloop_core.learner import LifelongLearner
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.records import Command, Snapshot
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.settings import NodeConfig
from airloop_ros.storage.keyframe_store import KeyframeStore, remove_unreferenced
from airloop_ros.pipeline.training.state_file import state_file
from airloop_ros.pipeline.training import learner_ops
from airloop_ros.pipeline.training.learner_ops import STEP_COUNTERS
from airloop_ros.pipeline.training.learner_process import LearnerProcess
from airloop_ros.pipeline.training.learner_setup import make_snapshot
from airloop_ros.pipeline.training.payload_stream import spool
from airloop_ros.pipeline.training.schedule import StepSchedule, max_debt
from airloop_ros.pipeline.training.trainer_state import StateKeeping

__all__ = ["Trainer"]

RESTART_MAX_S = 30.0     # back-off ceiling between learner process restarts
STABLE_S = 10.0          # a learner up this long is healthy again: the back-off starts over


class Trainer(StateKeeping):
    """``run()`` is the thread body, until ``stop`` is set (see module docstring).

    Callables: ``set_environment(name)`` (admission takes a loaded state's environment),
    ``wake_reembedder()`` (a new snapshot or a load), ``drop(reason, detail)``, ``busy()`` (retrieval
    or verification has work queued), ``last_image()`` (monotonic time of the newest image; None
    before the first), ``reembed_to(snapshot)`` (move the database to a consolidated model; returns
    when done or given up).

    ``config``: the node's configuration; the trainer reads its ``training``, ``state`` and ``reembed``
    sections, and hands the whole to the state file's check (a state must match the node's model,
    labels and learner settings; an adopted setting is set on it) and to the learner process, which
    builds its learner from it.
    """

    def __init__(self, config: NodeConfig, learner: LifelongLearner, pushes: DropOldestQueue, retrieval: RetrievalState,
                 selector: KeyframeSelector, stats: Stats, log, set_environment: Callable[[str], None],
                 wake_reembedder: Callable[[], None], drop: Callable[[str, str], None],
                 stop: threading.Event, busy: Callable[[], bool] | None = None,
                 last_image: Callable[[], float | None] | None = None,
                 reembed_to: Callable[[Snapshot], bool] | None = None):
        self.config = config
        self.training_cfg, self.state_cfg, self.reembed_cfg = config.training, config.state, config.reembed
        self.learner = learner
        self.pushes = pushes
        self.retrieval = retrieval
        self.selector = selector
        self.stats = stats
        self.log = log
        self.set_environment = set_environment
        self.wake_reembedder = wake_reembedder
        self.drop = drop
        self.stop = stop
        # True while retrieval or verification has work queued: no thread-mode step starts then (they
        # come first on a small CPU; training takes the idle time)
        self.busy = busy or (lambda: False)
        self.last_image = last_image or (lambda: None)
        self.reembed_to = reembed_to
        self.wake = threading.Condition()  # pushes, commands, stop
        # process mode: the child's handle (None until the thread starts it), why it is down, restarts
        self.remote: LearnerProcess | None = None
        self._commands: list[Command] = []
        self.latest: Snapshot = retrieval.query  # newest snapshot
        self.training_error: str | None = None
        self.last_losses: dict[str, float] = {}
        # steps owed by stored keyframes (training.steps_per_keyframe); trainer thread only
        t = self.training_cfg
        self.schedule = StepSchedule(t.steps_per_keyframe, max_debt(t.steps_per_keyframe, t.min_frames))
        self._last_save_mono = time.monotonic()
        self._saved_marker = (self.version, len(retrieval.db))
        self.learner_down: str | None = None
        self._restart_at = 0.0
        self._backoff = float(self.training_cfg.process_restart_s)
        self._up_since = 0.0
        self._consolidated_at: float | None = None   # last_image() when idle time was last used
        # held (a deactivated lifecycle node): no step, no idle consolidation; set from any thread,
        # sent to the learner process by the trainer thread (which alone numbers its messages)
        self.held = False
        self._held_sent = False
        own = state_file(self.state_cfg)
        if own and not os.path.exists(own):
            # no state yet: what a killed earlier run left of one (stores, temporaries) is nobody's
            remove_unreferenced(own, None)
            remove_stale_temporaries(own)
            db = retrieval.db
            if not len(db) and not db.has_store() and os.path.isdir(os.path.dirname(own)):
                db.use_store(KeyframeStore.create(own))  # beside the state from the start: no copy at the first save

    @property
    def mode(self) -> str:
        return self.training_cfg.mode

    # ---------------------------------------------------------------- views
    @property
    def version(self) -> int:
        return int(self.remote.version) if self.remote is not None else int(self.learner.version)

    @property
    def learner_env(self) -> str | None:
        if self.remote is not None:
            return self.remote.env
        return self.learner.env_name if self.learner.env_active else None

    def memory_fill(self) -> int:
        return int(self.remote.memory_fill) if self.remote is not None else int(len(self.learner.memory))

    def learner_pid(self) -> int | None:
        return self.remote.pid if self.remote is not None else None

    # ---------------------------------------------------------------- commands
    def hold(self, on: bool) -> None:
        """Stop (``on``) or resume training steps and idle consolidation; the memory and state stay."""
        self.held = bool(on)
        self.notify()

    def notify(self) -> None:
        with self.wake:
            self.wake.notify_all()

    def call(self, fn: Callable, wait_s: float):
        """Run ``fn`` on the trainer thread between steps; its result (or exception) after at most ``wait_s``."""
        return self.submit(fn).result(timeout=wait_s)

    def submit(self, fn: Callable) -> cf.Future:
        """:meth:`call` without waiting: ``fn`` runs on the trainer thread; its Future."""
        cmd = Command(fn)
        with self.wake:
            self._commands.append(cmd)
            self.wake.notify_all()
        return cmd.future

    def apply(self, name: str, *args) -> cf.Future:
        """A memory operation (:mod:`airloop_ros.pipeline.training.learner_ops`) on the trainer thread, in order with the pushes."""
        return self.submit(lambda: self.apply_now(name, *args))

    def apply_now(self, name: str, *args) -> None:
        """:meth:`apply` from the trainer thread itself."""
        if self.remote is not None:
            self.remote.send("op", name, args)
        else:
            self._events(learner_ops.apply(self.learner, name, args))

    def _events(self, events) -> None:
        for ev in events:
            if ev[0] == "count":
                self.stats.count(ev[1], ev[2])
            elif ev[0] == "drop":
                self.drop(ev[1], ev[2])
            elif ev[0] == "env":
                prev, name = ev[1], ev[2]
                self.log.info(f"learning environment {name!r}" if prev is None
                              else f"environment {prev!r} consolidated; now learning {name!r}")

    def fail_pending(self, exc: Exception) -> None:
        with self.wake:
            cmds, self._commands = self._commands, []
        for cmd in cmds:
            cmd.future.set_exception(exc)

    def _run_commands(self) -> None:
        with self.wake:
            cmds, self._commands = self._commands, []
        for cmd in cmds:
            try:
                cmd.future.set_result(cmd.fn())
            except Exception as exc:
                cmd.future.set_exception(exc)
        if cmds:
            self.schedule.memory_changed()   # a load, an environment, a memory operation

    # ---------------------------------------------------------------- consolidation
    def consolidate(self, steps: int, save: bool = True, interrupt: Callable[[], bool] | None = None) -> dict:
        """Up to ``steps`` steps on the memory, the database moved to the new model, the state saved.

        Runs on the trainer thread (a command, or the idle check) or, with the threads not started,
        on the caller's (``airloop-train``). ``interrupt()`` True (an image arrived: the robot moves
        again) ends the steps early. Returns ``{'steps', 'model_version', 'reembedded', 'saved',
        'memory', 'seconds'}``; ``steps`` counts steps that ran: a memory that yields no triplet
        (too few keyframes, no positives) stops early.
        """
        if int(steps) != steps or steps < 0:
            raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
        interrupt = interrupt or (lambda: False)
        t0 = time.monotonic()
        if self.remote is not None:
            if self.learner_down:
                raise RuntimeError(f"learner process down ({self.learner_down}): nothing to consolidate")
            out = self.remote.request("consolidate", int(steps), timeout=60.0 + 10.0 * steps, interrupt=interrupt)
            self._poll_remote()          # the snapshot it published before replying
            done = int(out["steps"])
            self.remote.version = max(self.remote.version, int(out["model_version"]))
        else:
            done = 0
            for _ in range(int(steps)):
                if self.stop.is_set() or interrupt() or not self._step(kind="idle"):
                    break
                done += 1
            if done:
                self.latest = make_snapshot(self.learner)
                self.stats.count("snapshots")
        snap = self.latest
        reembedded = False
        if done and self.reembed_cfg.enabled and self.reembed_to is not None:
            reembedded = bool(self.reembed_to(snap))
        saved = False
        st = self.state_cfg
        if save and st.path and (done or self.unsaved()):
            self.save(st.path, st.autosave_include_memory)
            saved = True
        self.stats.count("consolidations")
        self.stats.count("consolidation_steps", done)
        return {"steps": done, "model_version": snap.version, "reembedded": reembedded, "saved": saved,
                "memory": self.memory_fill(), "seconds": round(time.monotonic() - t0, 2)}

    def _idle_check(self) -> None:
        """``training.idle_after_s`` without an image: consolidate once, until images come again."""
        after = self.training_cfg.idle_after_s
        last = self.last_image()
        if (after <= 0 or last is None or not self.training_cfg.enabled or self.training_error or self.learner_down
                or self.held):
            return
        if last == self._consolidated_at or time.monotonic() - last < after:
            return
        self._consolidated_at = last
        try:
            out = self.consolidate(self.training_cfg.idle_steps,
                                   interrupt=lambda: self.stop.is_set() or self.last_image() != last)
            self.log.info(f"idle for {after:.0f} s: consolidated {out['steps']} steps (model version "
                          f"{out['model_version']}, re-embedded {out['reembedded']}, saved {out['saved']}) "
                          f"in {out['seconds']:.1f} s")
        except Exception as exc:
            self.drop("consolidation_error", f"{type(exc).__name__}: {exc}")
            self.log.debug(f"idle consolidation failed:\n{traceback.format_exc()}")

    # ---------------------------------------------------------------- training (thread mode)
    def _owe(self) -> None:
        self.stats.count("train_steps_owed", self.schedule.owe())

    def _drain_pushes(self) -> None:
        store_features = self.learner.store == "features"
        for frame, meta, feats in self.pushes.drain():
            if self.remote is not None:
                # what the memory stores travels, not both (a feature map or a frame)
                args = (None, np.asarray(feats), meta) if feats is not None and store_features else (frame, None, meta)
                self.remote.send("push", args)
                continue
            events = learner_ops.apply(self.learner, "push", (frame, feats, meta))
            self._events(events)
            if any(ev[0] == "count" and ev[1] == "memory_pushes" for ev in events):
                self._owe()

    def _step(self, kind: str = "owed") -> bool:
        """One training step; True when it ran (the memory yielded triplets)."""
        try:
            out = self.learner.step()
        except Exception as exc:
            self.training_error = f"{type(exc).__name__}: {exc}"
            self.log.error(f"training step failed; training stopped, retrieval continues with model "
                           f"version {self.retrieval.query.version}:\n{traceback.format_exc()}")
            return False
        if out is None:
            if kind == "owed":
                self.stats.count("train_steps_unservable")
            return False
        self.stats.count("train_steps")
        self.stats.count(STEP_COUNTERS[kind])
        self.last_losses = {k: float(v) for k, v in out.items()}
        # relative to the newest snapshot (a load replaces it with the loaded model's)
        if self.version - self.latest.version >= self.training_cfg.snapshot_every_steps:
            self.latest = make_snapshot(self.learner)
            self.stats.count("snapshots")
            self.wake_reembedder()
        return True

    def run(self) -> None:
        t = self.training_cfg
        if self.mode == "process" and t.enabled:   # a frozen node needs no learner process
            self._run_process()
            return
        extra_period = 1.0 / t.max_steps_per_s if t.max_steps_per_s > 0 else 0.0
        last_extra = 0.0
        while not self.stop.is_set():
            self._drain_pushes()  # first: a command about a keyframe (a verified loop) finds it stored
            self._run_commands()
            self._autosave()
            self._idle_check()
            idle = True
            if t.enabled and self.training_error is None and not self.held and not self.busy():
                if self.schedule.due:
                    served = self._step("owed" if t.steps_per_keyframe else "free")
                    forgiven = self.schedule.ran(served)   # unserved: its credit waits for the next keyframe
                    if forgiven:
                        self.stats.count("train_steps_forgiven", forgiven)
                    idle = not served
                elif extra_period and time.monotonic() - last_extra >= extra_period:
                    last_extra = time.monotonic()
                    idle = not self._step("extra")
            if idle:
                with self.wake:
                    self.wake.wait(timeout=0.02 if self.busy() else
                                   0.2 if not extra_period else max(0.01, min(0.2, extra_period)))

    # ---------------------------------------------------------------- process mode
    def _spawn(self, replay: bool = False) -> None:
        """(Re)start the learner process: from the current learner (fresh), or from the last restore
        point with the newest snapshot's weights and the log replayed (a restart)."""
        # up from its start: a state and a replay take seconds to stream, and a learner that is
        # killed STABLE_S after it was started has been healthy (its back-off starts over)
        self._up_since = time.monotonic()
        r = self.remote
        if r is None:
            r = self.remote = LearnerProcess(self.config, self.latest.model,
                                             log_size=2 * self.training_cfg.memory_capacity + 256,
                                             on_events=self._on_remote_events, on_snapshot=self._on_snapshot)
        if replay and r.restore is not None:
            state = r.restore
            weights = None
            if self.latest.version > r.restore_version:
                weights = state_to_bytes({"model": self.latest.model.state_dict(), "version": self.latest.version})
            r.start(state, weights, replay=True, version=max(self.latest.version, r.restore_version), env=r.env)
        else:
            env = self.learner.env_name if self.learner.env_active else None
            state = spool()   # the first restore point: streamed to disk, not held in the node's RAM
            write_payload(self.learner.state_dict(include_memory=True), state)
            r.start(state, None, version=self.learner.version, env=env)
            r.memory_fill = len(self.learner.memory)
            r.restore_version = int(self.learner.version)
            self.learner.memory.clear()   # the child holds it now; this copy would only cost RAM
        self.learner_down = None
        self._held_sent = False   # a new child starts unheld

    def _on_remote_events(self, counts: dict, events: list) -> None:
        for name, n in counts.items():
            self.stats.count(name, n)
        self._events(events)
        if self.remote is not None and self.remote.last_losses:
            self.last_losses = dict(self.remote.last_losses)

    def _on_snapshot(self, snap: Snapshot) -> None:
        if snap.version > self.latest.version:
            self.latest = snap
            self.stats.count("snapshots")
            self.wake_reembedder()

    def _poll_remote(self) -> None:
        r = self.remote
        r.poll()
        now = time.monotonic()
        if r.error is not None and self.learner_down is None:
            self.learner_down = r.error
            self.stats.count("learner_failures")
            self.stats.set("learner_last_failure", r.error)
            self._restart_at = now + self._backoff
            self.log.warning(f"learner process down ({r.error}); serving with model version {self.latest.version}, "
                             f"restarting in {self._backoff:.0f} s")
            if r.traceback:
                self.log.error(f"learner process failed:\n{r.traceback}")
            self._backoff = min(RESTART_MAX_S, 2 * self._backoff)
        elif self.learner_down is not None and now >= self._restart_at:
            lost_before, carried = r.lost, r.credit
            self._spawn(replay=True)
            self.stats.count("learner_restarts")
            self.stats.count("learner_steps_carried", int(carried + 1e-9))
            if r.lost > lost_before:
                self.stats.count("learner_keyframes_lost", r.lost - lost_before)
            self.log.info(f"learner process restarted (pid {r.pid}) from model version {self.latest.version}, "
                          f"{len(r.log)} keyframes and operations replayed, {carried:.1f} owed steps carried over")
        elif self.learner_down is None and now - self._up_since > STABLE_S:
            self._backoff = float(self.training_cfg.process_restart_s)

    def _run_process(self) -> None:
        """Process mode's round; the child stays up after ``stop`` for a final save (:meth:`close`)."""
        self._spawn()
        while not self.stop.is_set():
            self._drain_pushes()
            self._run_commands()
            self._poll_remote()
            # held: a deactivated node, or training.enabled turned off at runtime
            held = self.held or not self.training_cfg.enabled
            if held != self._held_sent and self.learner_down is None:
                self.remote.send("hold", held, logged=False)
                self._held_sent = held
            self._autosave()
            self._idle_check()
            with self.wake:
                self.wake.wait(timeout=0.05)

    def close(self) -> None:
        """End the learner process (after the thread stopped and any final save)."""
        if self.remote is not None:
            self.remote.release()
            self.remote = None
