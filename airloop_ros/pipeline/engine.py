"""The node's work, without ROS: frames in, loop candidates out, lifelong training beside.

:class:`Engine` composes one part per concurrent activity; each part is its
own module, owns its state and its one lock, gets what it needs at
construction (the queues, the shared records, callables into its neighbours)
and imports nothing from here:

* callers (ROS callbacks) -- :mod:`~airloop_ros.pipeline.admission`: validate, resize,
  tag with the current environment, enqueue into a bounded drop-oldest queue.
  O(image decode); callbacks never wait for any thread.
* worker thread -- :mod:`~airloop_ros.pipeline.worker`: pose at the image stamp,
  keyframe selection, descriptor with the query model, database query and
  insertion, the keyframe's :class:`~airloop_ros.pipeline.records.Matches` to
  ``on_matches``, keyframe to the trainer's queue. Frames are tagged on
  arrival, so an environment switch is in order with the frames however full
  the queues are.
* verification thread (``verification.enabled``) -- :mod:`~airloop_ros.pipeline.verifier`:
  the worker's ``on_matches``; features once per keyframe (kept in the
  database), the top matches checked geometrically against the keyframe's
  depth (:mod:`~airloop_ros.pipeline.depth_pairing`, paired by stamp) or monocularly,
  the kept ones on to the candidate output; a verified loop also becomes a
  positive pair of the training memory (a trainer command).
* candidate output -- :mod:`~airloop_ros.pipeline.candidates` (verification thread, or
  the worker's without verification): one :class:`Candidate` per match to
  ``on_candidate``.
* trainer thread -- :mod:`~airloop_ros.pipeline.training.trainer`: owns the learner (or, with
  ``training.mode`` process, the learner process: :mod:`~airloop_ros.pipeline.training.learner_process`);
  memory pushes and operations (:mod:`~airloop_ros.pipeline.training.learner_ops`), steps, inference
  snapshots, save / load commands, autosave, consolidation when the robot is idle.
* re-embedder thread (``reembed.enabled``) -- :mod:`~airloop_ros.pipeline.reembedder`:
  moves the query model to a newer snapshot and recomputes the database's
  descriptors with it in bounded slices (the stalest first), between queries;
  with frozen stages from the keyframes' trunk outputs the worker cached
  (:mod:`~airloop_ros.pipeline.trunk_cache`), so only the trained stages run again.
* fleet (``fleet.enabled``) -- :mod:`~airloop_ros.fleet.sharing`: the other robots'
  shared keyframes (added by the node's subscription callback), queried by the
  worker, verified by the verification thread; this robot's keyframes out.
* status -- :mod:`~airloop_ros.pipeline.status`: one view of all of them.

The database and the query model are one pair
(:class:`~airloop_ros.pipeline.retrieval.RetrievalState`, one lock): with re-embedding
on, the database follows the query model a slice at a time, so a query may
meet descriptors of older versions; ``model_version`` is always the query
descriptor's version and each match's record carries its own; a database that
cannot be re-embedded keeps its query model. Without re-embedding the
database keeps every keyframe's first descriptor (several versions, by
design) and the query model follows the trainer's snapshots.

The parts are sibling modules of ``airloop_ros`` rather than a package:
they sit beside the pieces they are built from (queues, keyframes, database,
pose history), the import order is flat (records <- parts <- engine), and
``from airloop_ros.pipeline.engine import Engine, Candidate, sidecar_path`` stays as
it was. Their construction from the configuration (which part takes which
sections) is :mod:`~airloop_ros.pipeline.engine_build`'s; what verification and the
backend send back (positive pairs, optimised poses) :mod:`~airloop_ros.pipeline.engine_feedback`'s.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import traceback
from typing import Callable

import numpy as np

from airloop_core.images import DepthImage
from airloop_core.learner import LifelongLearner
from airloop_ros.pipeline.engine_build import build_parts
from airloop_ros.pipeline.records import Candidate, Snapshot, sidecar_path
from airloop_ros.settings import NodeConfig, StateConfig, validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.pipeline.training.state_file import StateLock, state_file

__all__ = ["Candidate", "Engine", "sidecar_path"]


class Engine:
    """Online loop-closure detection with lifelong learning (see module docstring).

    ``params``: overrides of :data:`airloop_ros.settings.PARAMS` (validated), built once into
    :attr:`config` (:class:`~airloop_ros.settings.NodeConfig`); each part is handed only its
    sections (:mod:`airloop_ros.pipeline.engine_build`) and a runtime change set on them reaches it.
    ``on_candidate(Candidate)`` is called from the verification thread (the worker's without verification).
    ``logger``: anything with debug/info/warning/error (a logging.Logger or an
    rclpy logger). ``log``, ``on_candidate`` and ``_embed`` may be replaced
    before :meth:`start` (tests, benches): the setters hand the new one to the
    parts that use it.
    """

    def __init__(self, params: dict | None = None, on_candidate: Callable[[Candidate], None] | None = None,
                 logger=None, learner: LifelongLearner | None = None):
        # the composition root: the configuration built once, its sections handed to the parts
        self.config = cfg = NodeConfig.from_params(validate(params or {}))
        log = logger or logging.getLogger("airloop")
        # one node per state, before anything reads or cleans it
        self._lock = StateLock.acquire(state_file(cfg.state)) if cfg.state.path else None
        try:
            build_parts(self, cfg, on_candidate, log, learner)
            self._load_at_start(cfg.state, log)
            self._session_started()
        except BaseException:
            self._release_lock()
            raise

    @property
    def p(self) -> dict:
        """The parameters as a flat dict: a copy of :attr:`config` now (runtime changes and adopted
        settings included), for benches and tests; a change goes through ``config.set``."""
        return self.config.to_params()

    def _load_at_start(self, st: StateConfig, log) -> None:
        state = state_file(st)   # a relative state_path lies in state.directory, whatever the working folder
        if state and st.load_on_start:
            if os.path.exists(state):
                # A bad file is an error the operator must see: refuse to start rather than
                # autosave over it.
                self.trainer.install(state)
                log.info(f"loaded state {state} (model version {self.learner_version()})")
            else:
                log.warning(f"no state at {state} (state_path {st.path!r}"
                            f"{', state.directory ' + repr(st.directory) if st.directory else ''}): "
                            "starting empty; the first save creates it")
                self.stats.set("state_missing_at_start", state)

    def _session_started(self) -> None:
        """Keyframes numbered from here on are today's; the ones held now are older sessions'."""
        self.session_first_id = self.selector.next_id
        if self.proximity is not None:
            self.proximity.reset(self.session_first_id)

    # ================================================================ what tests and benches reach
    @property
    def log(self):
        return self._log

    @log.setter
    def log(self, logger) -> None:
        self._log = logger
        for part in (self.admission, self.trainer, self.reembedder, self.worker, self.verifier):
            if part is not None:
                part.log = logger

    @property
    def on_candidate(self) -> Callable[[Candidate], None]:
        return self.output.on_candidate

    @on_candidate.setter
    def on_candidate(self, fn: Callable[[Candidate], None]) -> None:
        self.output.on_candidate = fn

    @property
    def on_keyframe(self) -> Callable:
        """``fn(Matches)`` for every keyframe (worker thread), before its matches are checked."""
        return self.worker.on_keyframe

    @on_keyframe.setter
    def on_keyframe(self, fn: Callable) -> None:
        self.worker.on_keyframe = fn

    @property
    def _embed(self) -> Callable[[Snapshot, np.ndarray], np.ndarray]:
        return self.worker.embed

    @_embed.setter
    def _embed(self, fn: Callable[[Snapshot, np.ndarray], np.ndarray]) -> None:
        """Describe with ``fn`` everywhere (a test's stand-in): the split trunk/head form is left off."""
        self.worker.embed = fn
        self.reembedder.embed = fn
        self.worker.trunk = self.reembedder.trunk = None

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

    def submit_pose(self, stamp_ns: int, pose, covariance=None) -> bool:
        """Odometry sample (world <- body), with its 6x6 covariance when it has one. False when rejected (counted)."""
        return self.admission.submit_pose(stamp_ns, pose, covariance)

    def reject_image(self, reason: str, detail: str) -> None:
        """An image message that did not decode (counted as received, then dropped)."""
        self.admission.reject_image(reason, detail)

    def submit_image(self, stamp_ns: int, frame_id: str, rgb: np.ndarray) -> bool:
        """Decoded RGB frame; resized here so queues hold model-size frames only."""
        if self.pairing is not None:
            self.pairing.note_image(stamp_ns)
        latest = self.history.latest_stamp
        if latest is not None:
            # how far the odometry is behind this image as it arrives (inputs diagnostics)
            self.stats.set("odom_lag_s", max(0.0, stamp_ns * 1e-9 - latest))
        return self.admission.submit_image(stamp_ns, frame_id, rgb)

    def submit_depth(self, stamp_ns: int, depth: DepthImage) -> bool:
        """A decoded depth image (:func:`airloop_core.images.decode_depth`) for the keyframe of its stamp."""
        if self.pairing is None:
            return False
        if not depth.valid.any():
            self.drop("depth_no_valid_pixels", "depth image without one valid pixel (NaN, zero or negative)")
            return False
        metres = np.where(depth.valid, depth.metres, np.float32(np.nan)).astype(np.float32)
        self.pairing.add(int(stamp_ns), metres)
        self.stats.count("depth_images")
        return True

    def set_camera_info(self, K, width: int, height: int, D=(), distortion_model: str = "") -> bool:
        """The colour camera's K (3x3) for the image size it was calibrated at, and its lens distortion
        (CameraInfo.d and distortion_model; empty: none); False (counted) when unusable."""
        return self.verifier is not None and self.verifier.set_camera_info(K, width, height, D, distortion_model)

    def set_body_T_camera(self, T) -> None:
        """The camera's pose in the body frame (4x4, from tf) for the verifications to come."""
        if self.verifier is not None:
            self.verifier.set_body_T_camera(T)

    # ================================================================ verified loops, optimised poses
    def _busy(self) -> bool:
        """Retrieval or verification has work waiting: training does not start a step."""
        return len(self._frames) > 0 or (self.verifier is not None and self.verifier.pending() > 0)

    def _on_verified(self, query_id: int, match_id: int, query_pose=None, check=None) -> None:
        """A verified loop (verification thread): :meth:`LoopFeedback.on_verified`."""
        self.feedback.on_verified(query_id, match_id, query_pose, check)

    def update_map_poses(self, ids, poses, groups, newest_id: int, newest_covariance) -> int:
        """The backend's KeyframePoses: :meth:`LoopFeedback.update_map_poses`."""
        return self.feedback.update_map_poses(ids, poses, groups, newest_id, newest_covariance)

    def update_keyframe_poses(self, stamps_ns, poses) -> int:
        """Optimised keyframe poses (labels.pose_source backend): :meth:`LoopFeedback.update_keyframe_poses`."""
        return self.feedback.update_keyframe_poses(stamps_ns, poses)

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
        path = path or self.config.state.path
        if not path:
            raise ValueError("no path given and the state_path parameter is empty")
        return self.trainer.call(lambda: self.trainer.save(path, include_memory), wait_s)

    def load_state(self, path: str = "", wait_s: float = 120.0) -> dict:
        path = path or self.config.state.path
        if not path:
            raise ValueError("no path given and the state_path parameter is empty")
        out = self.trainer.call(lambda: self.trainer.load(path), wait_s)
        self._session_started()
        return out

    def consolidate(self, steps: int = 0, wait_s: float = 3600.0) -> dict:
        """:meth:`Trainer.consolidate` of ``steps`` (0: ``training.idle_steps``): on the trainer thread
        when the engine runs (a new image ends it early), else here."""
        steps = int(steps) or self.config.training.idle_steps
        if not self.alive().get("airloop-trainer"):
            return self.trainer.consolidate(steps)
        last = self.admission.last_image_mono
        return self.trainer.call(lambda: self.trainer.consolidate(
            steps, interrupt=lambda: self.admission.last_image_mono != last), wait_s)

    def _reembed_to(self, snap: Snapshot) -> bool:
        """The database moved to ``snap`` (a consolidation's model): here when the threads are not
        running, else by the re-embedder thread, waited for (bounded) so that the save that follows
        holds the new descriptors."""
        if not self.alive().get("airloop-reembed"):
            return self.reembed_now(snap)
        self.reembedder.move_to(snap)   # that thread moves the query model now and re-embeds
        deadline = time.monotonic() + self.config.training.idle_reembed_wait_s
        while time.monotonic() < deadline and not self._stop.is_set():
            with self.retrieval.lock:
                r = self.retrieval
                # every keyframe at the consolidated model or newer (the query may move on past it)
                if r.query.version >= snap.version and not r.db.lag(snap.version)["behind"]:
                    return True
            time.sleep(0.05)
        return False

    def reembed_now(self, snap: Snapshot | None = None) -> bool:
        """Re-embed the database with ``snap`` (default the newest): :meth:`Reembedder.reembed_now`."""
        return self.reembedder.reembed_now(snap)

    # ================================================================ threads
    def start(self) -> None:
        if self._threads:
            raise RuntimeError("engine already started")
        parts = [("airloop-worker", self.worker), ("airloop-trainer", self.trainer)]
        if self.verifier is not None:
            parts.append(("airloop-verifier", self.verifier))
        if self.config.reembed.enabled:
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
        if self.verifier is not None:
            self.verifier.close()
        self.trainer.notify()
        self.reembedder.notify()
        for t in self._threads:
            t.join(timeout_s)
        self.trainer.fail_pending(RuntimeError("engine stopped"))
        st = self.config.state
        path = st.path
        if (final_save and path and st.autosave_period_s > 0 and self.trainer.unsaved()
                and not any(t.is_alive() for t in self._threads)):
            try:
                self.trainer.save(path, st.autosave_include_memory)
                self.log.info(f"saved state to {path} on shutdown")
            except Exception as exc:
                self.log.error(f"saving state on shutdown failed: {exc}")
        self.trainer.close()   # the learner process (process mode), after the final save that asks it
        self.retrieval.db.release_store()  # a node started after this one may write to the state's store
        self._threads = []
        self._release_lock()

    def _release_lock(self) -> None:
        if getattr(self, "_lock", None) is not None:
            self._lock.release()
            self._lock = None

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
        """One consistent view for diagnostics and tests (:class:`airloop_ros.pipeline.status.StatusView`)."""
        out = self._status()
        if self.verifier is not None:
            out.update(self.verifier.view())
        if self.fleet is not None:
            out.update(self.fleet.view())
        if self.proximity is not None:
            out.update({f"proximity.{k}": v for k, v in self.proximity.view().items()})
        return out
