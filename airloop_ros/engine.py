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
* verification thread (``verification.enabled``) -- :mod:`~airloop_ros.verifier`:
  the worker's ``on_matches``; features once per keyframe (kept in the
  database), the top matches checked geometrically against the keyframe's
  depth (:mod:`~airloop_ros.depth_pairing`, paired by stamp) or monocularly,
  the kept ones on to the candidate output; a verified loop also becomes a
  positive pair of the training memory (a trainer command).
* candidate output -- :mod:`~airloop_ros.candidates` (verification thread, or
  the worker's without verification): one :class:`Candidate` per match to
  ``on_candidate``.
* trainer thread -- :mod:`~airloop_ros.trainer`: owns the learner (or, with
  ``training.mode`` process, the learner process: :mod:`~airloop_ros.learner_process`);
  memory pushes and operations (:mod:`~airloop_ros.learner_ops`), steps, inference
  snapshots, save / load commands, autosave, consolidation when the robot is idle.
* re-embedder thread (``reembed.enabled``) -- :mod:`~airloop_ros.reembedder`:
  moves the query model to a newer snapshot and recomputes the database's
  descriptors with it in bounded slices (the stalest first), between queries;
  with frozen stages from the keyframes' trunk outputs the worker cached
  (:mod:`~airloop_ros.trunk_cache`), so only the trained stages run again.
* fleet (``fleet.enabled``) -- :mod:`~airloop_ros.fleet`: the other robots'
  shared keyframes (added by the node's subscription callback), queried by the
  worker, verified by the verification thread; this robot's keyframes out.
* status -- :mod:`~airloop_ros.status`: one view of all of them.

The database and the query model are one pair
(:class:`~airloop_ros.retrieval.RetrievalState`, one lock): with re-embedding
on, the database follows the query model a slice at a time, so a query may
meet descriptors of older versions; ``model_version`` is always the query
descriptor's version and each match's record carries its own; a database that
cannot be re-embedded keeps its query model. Without re-embedding the
database keeps every keyframe's first descriptor (several versions, by
design) and the query model follows the trainer's snapshots.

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
import time
import traceback
from typing import Callable

import numpy as np
import torch

from airloop_core.geometry import pose_to_matrix
from airloop_core.images import DepthImage
from airloop_core.learner import LifelongLearner
from airloop_core.memory import FrameMeta
from airloop_core.proximity import ProximityConfig

from .admission import Admission
from .allocator import limit_arenas
from .candidates import CandidateOutput
from .database import KeyframeDatabase
from .depth_pairing import DepthPairing
from .fleet import FleetStore
from .keyframes import KeyframeSelector
from .learner_setup import learner_from_params, make_snapshot
from .node_state import StateLock, state_file
from .params import validate
from .pose_history import PoseHistory
from .proximity import ProximityMap
from .queues import DropOldestQueue
from .records import Candidate, Snapshot, embed_snapshot, sidecar_path
from .reembedder import Reembedder
from .retrieval import RetrievalState
from .stats import Stats
from .status import StatusView
from .trainer import Trainer
from .trunk_cache import TrunkCache
from .verifier import VerificationStage
from .worker import Worker

__all__ = ["Candidate", "Engine", "sidecar_path"]


class Engine:
    """Online loop-closure detection with lifelong learning (see module docstring).

    ``params``: overrides of :data:`airloop_ros.params.PARAMS` (validated).
    ``on_candidate(Candidate)`` is called from the verification thread (the worker's without verification).
    ``logger``: anything with debug/info/warning/error (a logging.Logger or an
    rclpy logger). ``log``, ``on_candidate`` and ``_embed`` may be replaced
    before :meth:`start` (tests, benches): the setters hand the new one to the
    parts that use it.
    """

    def __init__(self, params: dict | None = None, on_candidate: Callable[[Candidate], None] | None = None,
                 logger=None, learner: LifelongLearner | None = None):
        self.p = p = validate(params or {})
        log = logger or logging.getLogger("airloop")
        # one node per state, before anything reads or cleans it
        self._lock = StateLock.acquire(state_file(p)) if p["state_path"] else None
        try:
            self._build(p, on_candidate, log, learner)
        except BaseException:
            self._release_lock()
            raise

    def _build(self, p: dict, on_candidate, log, learner) -> None:
        self.stats = Stats()
        if p["torch_threads"] > 0:
            torch.set_num_threads(p["torch_threads"])
        limit_arenas(p["memory.malloc_arenas"])  # before this engine starts its threads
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
        self.fleet = (FleetStore.from_params(p, self.retrieval.query.model, self.stats, self.admission.drop)
                      if p["fleet.enabled"] else None)
        self.output = CandidateOutput(self.stats, on_candidate, robot_id=self.fleet.robot_id if self.fleet else "")
        self.pairing = (DepthPairing(p["depth.buffer_size"], int(round(p["depth.tolerance_s"] * 1e9)),
                                     self.admission.drop) if p["depth.topic"] else None)
        self.verifier = (VerificationStage(p, self.retrieval, self.pairing, self.stats, log, self.output,
                                           self.admission.drop, self._stop, on_verified=self._on_verified,
                                           fleet=self.fleet)
                         if p["verification.enabled"] else None)
        self.trainer = Trainer(p, learner, self._pushes, self.retrieval, self.selector, self.stats, log,
                               set_environment=self.admission.set_environment,
                               wake_reembedder=lambda: self.reembedder.notify(),
                               drop=self.admission.drop, stop=self._stop, busy=self._busy,
                               last_image=lambda: self.admission.last_image_mono, reembed_to=self._reembed_to)
        self._backend_poses: dict[int, np.ndarray] = {}  # keyframe id -> pose last handed to the memory
        # Frozen stages: the worker describes through their output once per keyframe (the trainer's
        # memory item too), and the re-embedder runs only the trained stages on what it cached.
        trunk = (TrunkCache(p["reembed.trunk_cache_mb"] * 2**20 if p["reembed.enabled"] else 0, self.stats)
                 if learner.model.freeze_stages > 0 else None)
        self.reembedder = Reembedder(p, self.retrieval, self.stats, log, embed_snapshot,
                                     latest=lambda: self.trainer.latest, stop=self._stop, busy=self._busy,
                                     trunk=trunk if trunk is not None and trunk.max_bytes else None)
        self.proximity = (ProximityMap(ProximityConfig(p["proximity.base_radius_m"], p["proximity.n_sigma"],
                                                       p["proximity.max_radius_m"], p["proximity.drift_per_m"],
                                                       p["proximity.max_yaw_deg"], p["proximity.max_per_keyframe"]),
                                       self.stats, log, self.admission.drop)
                          if p["proximity.enabled"] and self.verifier is not None else None)
        self.worker = Worker(p, self._frames, self._pushes, self.history, self.selector, self.retrieval,
                             self.stats, log, embed_snapshot, latest=lambda: self.trainer.latest,
                             on_matches=self.verifier or self.output,
                             begin_environment=self.admission.begin_environment,
                             wake_trainer=self.trainer.notify, drop=self.admission.drop, stop=self._stop,
                             fleet=self.fleet, trunk=trunk, pairing=self.pairing, proximity=self.proximity)
        if self.pairing is not None and p["depth.buffer_size"] < p["image.queue_size"]:
            log.warning(f"depth.buffer_size {p['depth.buffer_size']} < image.queue_size {p['image.queue_size']}: "
                        "when the worker lags, keyframes lose their depth before verification (depth_evicted)")
        self._status = StatusView(p, self.stats, self.admission, self.trainer, self.retrieval, self._frames,
                                  self._pushes, self.selector, self.alive)
        self._log = log
        state = state_file(p)   # a relative state_path lies in state.directory, whatever the working folder
        if state and p["load_on_start"]:
            if os.path.exists(state):
                # A bad file is an error the operator must see: refuse to start rather than
                # autosave over it.
                self.trainer.install(state)
                log.info(f"loaded state {state} (model version {self.learner_version()})")
            else:
                log.warning(f"no state at {state} (state_path {p['state_path']!r}"
                            f"{', state.directory ' + repr(p['state.directory']) if p['state.directory'] else ''}): "
                            "starting empty; the first save creates it")
                self.stats.set("state_missing_at_start", state)
        self._session_started()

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

    def _on_verified(self, query_id: int, match_id: int) -> None:
        """A verified loop is a positive pair whatever the poses say (verification.positive_labels); one to an
        older session's keyframe brings that keyframe into the memory first (training.cross_session_positives)."""
        if not self.p["training.enabled"]:
            return
        if self.p["training.cross_session_positives"] and match_id < self.session_first_id <= query_id:
            self.trainer.submit(lambda: self._cross_session_positive(query_id, match_id))
            return
        if self.p["verification.positive_labels"]:
            self.trainer.apply("mark_positive", query_id, match_id)

    def _cross_session_positive(self, query_id: int, match_id: int) -> None:
        """Trainer thread: the older keyframe's stored thumbnail (what the memory trains on when it
        does not hold that keyframe) to :func:`airloop_ros.learner_ops.cross_session_positive`."""
        with self.retrieval.lock:
            db = self.retrieval.db
            if match_id not in db:
                self.stats.count("cross_session_positive_unknown")
                return
            rec = db.record(match_id)
            try:
                rgb = db.thumbnails([match_id])[0]
            except (KeyError, ValueError, OSError):  # a store without it (reembed off, or a torn older store)
                rgb = None
        meta = FrameMeta(id=match_id, stamp=rec.stamp, env=rec.env, pose=rec.pose)
        self.trainer.apply_now("cross_session_positive", query_id, match_id, rgb, meta)

    def update_map_poses(self, ids, poses, groups, newest_id: int, newest_covariance) -> int:
        """The backend's KeyframePoses (:class:`airloop_ros.proximity.ProximityMap`); how many poses were taken."""
        if self.proximity is None:
            return 0
        self.stats.count("map_pose_messages")
        ids = np.asarray(ids, np.int64).reshape(-1)
        with self.retrieval.lock:
            held = np.isin(ids, np.asarray(self.retrieval.db.ids(), np.int64))

        def odom_of(kid: int):
            with self.retrieval.lock:
                db = self.retrieval.db
                return db.record(kid).pose if kid in db else None
        return self.proximity.update(ids, poses, groups, newest_id, newest_covariance, held, odom_of)

    def update_keyframe_poses(self, stamps_ns, poses) -> int:
        """Relabel the training memory with optimised keyframe poses (labels.pose_source backend).

        ``stamps_ns`` (n,) keyframe image stamps, ``poses`` (n, 7) world <- body
        in the backend's map frame. Stamps of no keyframe are skipped; poses that
        moved less than 1 mm / 0.01 degree since last time are not sent again.
        The newest matched keyframe's map <- odom correction moves the odometry
        poses of keyframes pushed later (until the next update). The relabelling
        runs on the trainer thread (a command); returns how many poses were sent.
        """
        poses = np.asarray(poses, np.float64).reshape(-1, 7)
        stamps = [int(s) for s in stamps_ns]
        if len(stamps) != len(poses):
            raise ValueError(f"update_keyframe_poses: {len(stamps)} stamps but {len(poses)} poses")
        with self.retrieval.lock:
            db = self.retrieval.db
            # (keyframe id, index into poses) for the stamps that are keyframes: one lookup for the path
            found = [(k, i) for i, k in enumerate(db.ids_at_stamps(stamps)) if k is not None]
            odom = {k: db.record(k).pose for k, _ in found}
        ids, send = [], []
        for kid, i in found:
            old = self._backend_poses.get(kid)
            if old is not None and np.abs(old[:3] - poses[i, :3]).max() < 1e-3 \
                    and abs(abs(float(np.dot(old[3:], poses[i, 3:]))) - 1.0) < 1e-8:
                continue
            ids.append(kid)
            send.append(poses[i])
        if found:
            newest, i = max(found)
            if odom[newest] is not None:
                self.worker.label_correction = pose_to_matrix(poses[i]) @ np.linalg.inv(pose_to_matrix(odom[newest]))
        if not ids or not self.p["training.enabled"]:
            return 0
        for kid, pose in zip(ids, send):
            self._backend_poses[kid] = pose.copy()
        ids_a, poses_a = np.array(ids, np.uint64), np.array(send)

        self.trainer.apply("update_poses", ids_a, poses_a)
        return len(ids)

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
        out = self.trainer.call(lambda: self.trainer.load(path), wait_s)
        self._session_started()
        return out

    def consolidate(self, steps: int = 0, wait_s: float = 3600.0) -> dict:
        """:meth:`Trainer.consolidate` of ``steps`` (0: ``training.idle_steps``): on the trainer thread
        when the engine runs (a new image ends it early), else here."""
        steps = int(steps) or self.p["training.idle_steps"]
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
        deadline = time.monotonic() + self.p["training.idle_reembed_wait_s"]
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
        if self.verifier is not None:
            self.verifier.close()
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
        """One consistent view for diagnostics and tests (:class:`airloop_ros.status.StatusView`)."""
        out = self._status()
        if self.verifier is not None:
            out.update(self.verifier.view())
        if self.fleet is not None:
            out.update(self.fleet.view())
        if self.proximity is not None:
            out.update({f"proximity.{k}": v for k, v in self.proximity.view().items()})
        return out
