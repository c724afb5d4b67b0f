"""The node's work, without ROS: frames in, loop candidates out, lifelong training beside.

:class:`Engine` composes one part per concurrent activity; each part is its
own module, owns its state and its one lock, gets what it needs at
construction (the queues, the shared records, callables into its neighbours)
and imports nothing from here:

* callers (ROS callbacks) -- :mod:`~airloop_ros.admission`: validate, resize,
  tag with the current environment, enqueue into a bounded drop-oldest queue.
  O(image decode); callbacks never wait for any thread.
* worker thread -- :mod:`~airloop_ros.worker`: pose at the image stamp,
  keyframe selection, descriptor with the query model, database query and
  insertion, the keyframe's :class:`~airloop_ros.records.Matches` to
  ``on_matches``, keyframe to the trainer's queue. Frames are tagged on
  arrival, so an environment switch is in order with the frames however full
  the queues are.
* candidate output -- :mod:`~airloop_ros.candidates` (on the worker thread):
  one :class:`Candidate` per match to ``on_candidate``. The worker hands it
  its matches through ``on_matches``: a verification stage goes in between.
* trainer thread -- :mod:`~airloop_ros.trainer`: owns the learner; memory
  pushes, steps, inference snapshots, save / load commands, autosave.
* re-embedder thread (``reembed.enabled``) -- :mod:`~airloop_ros.reembedder`:
  recomputes the database's descriptors with a newer snapshot and swaps them
  with the query model in one step.
* status -- :mod:`~airloop_ros.status`: one view of all of them.

The database and the query model are one pair
(:class:`~airloop_ros.retrieval.RetrievalState`, one lock), only ever replaced
together: with re-embedding on, queries and database always come from one
model version (the ``model_version`` of each candidate); a database that
cannot be re-embedded keeps its query model. Without re-embedding the
database keeps every keyframe's first descriptor (several versions, by
design) and the query model follows the trainer's snapshots; ``model_version``
is then the query descriptor's version.

The parts are sibling modules of ``airloop_ros`` rather than a package:
they sit beside the pieces they are built from (queues, keyframes, database,
pose history), the import order is flat (records <- parts <- engine), and
``from airloop_ros.engine import Engine, Candidate, sidecar_path`` stays as
it was.
"""

from __future__ import annotations

import logging
import os
import threading
import traceback
from typing import Callable

import numpy as np
import torch

from airloop_core.learner import LifelongLearner

from .admission import Admission
from .candidates import CandidateOutput
from .database import KeyframeDatabase
from .keyframes import KeyframeSelector
from .params import validate
from .pose_history import PoseHistory
from .queues import DropOldestQueue
from .records import Candidate, Snapshot, embed_snapshot, sidecar_path
from .reembedder import Reembedder
from .retrieval import RetrievalState
from .stats import Stats
from .status import StatusView
from .trainer import Trainer, learner_from_params, make_snapshot
from .worker import Worker

__all__ = ["Candidate", "Engine", "sidecar_path"]


class Engine:
    """Online loop-closure detection with lifelong learning (see module docstring).

    ``params``: overrides of :data:`airloop_ros.params.PARAMS` (validated).
    ``on_candidate(Candidate)`` is called from the worker thread.
    ``logger``: anything with debug/info/warning/error (a logging.Logger or an
    rclpy logger). ``log``, ``on_candidate`` and ``_embed`` may be replaced
    before :meth:`start` (tests, benches): the setters hand the new one to the
    parts that use it.
    """

    def __init__(self, params: dict | None = None, on_candidate: Callable[[Candidate], None] | None = None,
                 logger=None, learner: LifelongLearner | None = None):
        self.p = p = validate(params or {})
        log = logger or logging.getLogger("airloop")
        self.stats = Stats()
        if p["torch_threads"] > 0:
            torch.set_num_threads(p["torch_threads"])
        self.input_size = (p["model.input_height"], p["model.input_width"])
        self.history = PoseHistory(p["odom.history_size"], p["odom.tolerance_s"], p["odom.max_gap_s"],
                                   p["odom.quat_tolerance"], p["odom.reset_backward_jump_s"])
        self.selector = KeyframeSelector(p["keyframes.min_distance_m"], p["keyframes.min_rotation_deg"],
                                         p["keyframes.max_interval_s"], p["keyframes.min_interval_s"])
        self._frames = DropOldestQueue(p["image.queue_size"])
        self._pushes = DropOldestQueue(p["training.queue_size"])
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

        learner = learner if learner is not None else learner_from_params(p)
        db = KeyframeDatabase(p["model.dim"], p["retrieval.within_environment"], p["reembed.thumbnail_quality"],
                              keep_thumbnails=p["reembed.enabled"])
        self.retrieval = RetrievalState(db, make_snapshot(learner), p["reembed.enabled"])
        self.admission = Admission(self._frames, self.history, self.stats, log, self.input_size,
                                   p["environment.initial"], p["odom.reset_backward_jump_s"])
        self.output = CandidateOutput(self.stats, on_candidate)
        self.trainer = Trainer(p, learner, self._pushes, self.retrieval, self.selector, self.stats, log,
                               set_environment=self.admission.set_environment,
                               wake_reembedder=lambda: self.reembedder.notify(),
                               drop=self.admission.drop, stop=self._stop)
        self.reembedder = Reembedder(p, self.retrieval, self.stats, log, embed_snapshot,
                                     latest=lambda: self.trainer.latest, stop=self._stop)
        self.worker = Worker(p, self._frames, self._pushes, self.history, self.selector, self.retrieval,
                             self.stats, log, embed_snapshot, latest=lambda: self.trainer.latest,
                             on_matches=self.output, begin_environment=self.admission.begin_environment,
                             wake_trainer=self.trainer.notify, drop=self.admission.drop, stop=self._stop)
        self._status = StatusView(p, self.stats, self.admission, self.trainer, self.retrieval, self._frames,
                                  self._pushes, self.selector, self.alive)
        self._log = log
        state = p["state_path"]
        if state and p["load_on_start"] and os.path.exists(state):
            # A bad file is an error the operator must see: refuse to start rather than
            # autosave over it.
            self.trainer.install(state)
            log.info(f"loaded state {state} (model version {self.learner_version()})")

    # ================================================================ what tests and benches reach
    @property
    def log(self):
        return self._log

    @log.setter
    def log(self, logger) -> None:
        self._log = logger
        for part in (self.admission, self.trainer, self.reembedder, self.worker):
            part.log = logger

    @property
    def on_candidate(self) -> Callable[[Candidate], None]:
        return self.output.on_candidate

    @on_candidate.setter
    def on_candidate(self, fn: Callable[[Candidate], None]) -> None:
        self.output.on_candidate = fn

    @property
    def _embed(self) -> Callable[[Snapshot, np.ndarray], np.ndarray]:
        return self.worker.embed

    @_embed.setter
    def _embed(self, fn: Callable[[Snapshot, np.ndarray], np.ndarray]) -> None:
        self.worker.embed = fn
        self.reembedder.embed = fn

    @property
    def learner(self) -> LifelongLearner:
        return self.trainer.learner

    @property
    def db(self) -> KeyframeDatabase:
        return self.retrieval.db

    @property
    def _db_lock(self):
        return self.retrieval.lock

    @property
    def _query(self) -> Snapshot:
        return self.retrieval.query

    @property
    def _wake(self) -> threading.Condition:
        return self.trainer.wake

    @property
    def training_error(self) -> str | None:
        return self.trainer.training_error

    @property
    def last_losses(self) -> dict[str, float]:
        return self.trainer.last_losses

    def learner_version(self) -> int:
        return self.trainer.version

    # ================================================================ inputs (callbacks)
    def drop(self, reason: str, detail: str = "") -> None:
        """Count a dropped/rejected input; WARN the first time a reason occurs."""
        self.admission.drop(reason, detail)

    def submit_pose(self, stamp_ns: int, pose) -> bool:
        """Odometry sample (world <- body). False when rejected (counted)."""
        return self.admission.submit_pose(stamp_ns, pose)

    def reject_image(self, reason: str, detail: str) -> None:
        """An image message that did not decode (counted as received, then dropped)."""
        self.admission.reject_image(reason, detail)

    def submit_image(self, stamp_ns: int, frame_id: str, rgb: np.ndarray) -> bool:
        """Decoded RGB frame; resized here so queues hold model-size frames only."""
        return self.admission.submit_image(stamp_ns, frame_id, rgb)

    def begin_environment(self, name: str) -> dict:
        """Frames received from now on belong to environment ``name``.

        Returns ``{'previous', 'model_version', 'unchanged'}``. Frames carry the
        environment they were received in, so the switch is in order with them
        however long the queues are. The learner consolidates the previous
        environment (importances, teacher) and starts ``name`` when the first
        keyframe of ``name`` reaches its memory: training steps in between still
        belong to the previous environment, and an environment that never got a
        keyframe (``environment.initial`` before a bag's first switch, or several
        switches in a row) is never consolidated as if it had been learned.
        """
        prev, unchanged = self.admission.begin_environment(name)
        return {"previous": prev, "model_version": self.learner_version(), "unchanged": unchanged}

    @property
    def environment(self) -> str:
        return self.admission.environment

    # ================================================================ services
    def save_state(self, path: str = "", include_memory: bool = False, wait_s: float = 120.0) -> dict:
        """Learner state to ``path`` (default state_path) + keyframe database beside it."""
        path = path or self.p["state_path"]
        if not path:
            raise ValueError("no path given and the state_path parameter is empty")
        return self.trainer.call(lambda: self.trainer.save(path, include_memory), wait_s)

    def load_state(self, path: str = "", wait_s: float = 120.0) -> dict:
        path = path or self.p["state_path"]
        if not path:
            raise ValueError("no path given and the state_path parameter is empty")
        return self.trainer.call(lambda: self.trainer.load(path), wait_s)

    def reembed_now(self, snap: Snapshot | None = None) -> bool:
        """Re-embed the database with ``snap`` (default the newest): :meth:`Reembedder.reembed_now`."""
        return self.reembedder.reembed_now(snap)

    # ================================================================ threads
    def start(self) -> None:
        if self._threads:
            raise RuntimeError("engine already started")
        parts = [("airloop-worker", self.worker), ("airloop-trainer", self.trainer)]
        if self.p["reembed.enabled"]:
            parts.append(("airloop-reembed", self.reembedder))
        self._threads = [threading.Thread(target=self._guard(part.run), name=name, daemon=True)
                         for name, part in parts]
        for t in self._threads:
            t.start()

    def stop(self, timeout_s: float = 30.0, final_save: bool = True) -> None:
        """Stop the threads; with autosave configured, save once more if anything changed."""
        self._stop.set()
        self._frames.close()
        self._pushes.close()
        self.trainer.notify()
        self.reembedder.notify()
        for t in self._threads:
            t.join(timeout_s)
        self.trainer.fail_pending(RuntimeError("engine stopped"))
        path = self.p["state_path"]
        if (final_save and path and self.p["autosave_period_s"] > 0 and self.trainer.unsaved()
                and not any(t.is_alive() for t in self._threads)):
            try:
                self.trainer.save(path, self.p["autosave_include_memory"])
                self.log.info(f"saved state to {path} on shutdown")
            except Exception as exc:
                self.log.error(f"saving state on shutdown failed: {exc}")
        self._threads = []

    def _guard(self, fn):
        def run():
            try:
                fn()
            except Exception:  # a bug, not bad input: make it loud and visible in diagnostics
                tb = traceback.format_exc()
                self.stats.set(f"thread_error_{threading.current_thread().name}", tb.splitlines()[-1])
                self.log.error(f"{threading.current_thread().name} died:\n{tb}")
        return run

    def alive(self) -> dict[str, bool]:
        return {t.name: t.is_alive() for t in self._threads}

    # ================================================================ status
    def status(self) -> dict:
        """One consistent view for diagnostics and tests (:class:`airloop_ros.status.StatusView`)."""
        return self._status()
