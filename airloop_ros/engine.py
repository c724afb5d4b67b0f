"""The node's work, without ROS: frames in, loop candidates out, lifelong training beside.

Threads (callbacks never wait for any of them):

* callers (ROS callbacks) -- :meth:`Engine.submit_image` / :meth:`submit_pose`:
  validate, resize, enqueue into a bounded drop-oldest queue. O(image decode).
* worker -- pose at the image stamp, keyframe selection, embedding with the
  inference snapshot, query of the keyframe database, candidate callback,
  keyframe handed to the trainer. Frames are tagged on arrival with the current
  environment, so a switch is in order with the frames however full the queues.
* trainer -- owns the :class:`LifelongLearner`: pushes keyframes into its
  memory (starting the keyframe's environment there first when it is a new
  one, which consolidates the previous environment), runs ``step()`` whenever
  the memory yields triplets, copies the
  weights into a new inference snapshot every ``snapshot_every_steps``, runs
  save / load requests between steps, autosaves. An
  exception in ``step()`` stops training (ERROR in status, traceback logged
  once); retrieval goes on with the last snapshot; a successful load restarts it.
* re-embedder (``reembed.enabled``) -- when a snapshot is
  ``min_version_delta`` steps ahead of the database, recomputes every stored
  keyframe's descriptor from its thumbnail with that snapshot, catches up the
  keyframes added meanwhile, and swaps descriptors and query model together
  under the database lock: queries and database then always come from one
  model version (the ``model_version`` of each candidate). Without
  re-embedding the query model follows every snapshot and ``model_version`` is
  the query descriptor's version.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import os
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from airloop_core.learner import LifelongLearner
from airloop_core.memory import FrameMeta, PoseLabeler
from airloop_core.model import frames_to_tensor

from .conversions import resize_rgb
from .database import KeyframeDatabase
from .keyframes import KeyframeSelector
from .params import validate
from .pose_history import PoseHistory, PoseRejected
from .queues import DropOldestQueue
from .stats import Stats

__all__ = ["Candidate", "Engine", "sidecar_path"]


def sidecar_path(state_path: str) -> str:
    """Where the keyframe database of a learner state file lives."""
    return f"{state_path}.keyframes.npz"


@dataclass(frozen=True)
class Candidate:
    """An accepted loop closure: the query keyframe revisits the match keyframe."""

    query_id: int
    query_stamp_ns: int
    query_frame_id: str
    query_pose: np.ndarray | None
    match_id: int
    match_stamp_ns: int
    match_pose: np.ndarray | None
    similarity: float
    environment: str
    model_version: int
    latency_s: float  # image enqueue -> candidate ready (monotonic clock)


@dataclass
class _Frame:
    stamp_ns: int
    frame_id: str
    rgb: np.ndarray  # model input size
    env: str
    t_enqueue: float


@dataclass
class _Snapshot:
    version: int
    model: torch.nn.Module


@dataclass
class _Command:
    fn: Callable
    future: cf.Future = field(default_factory=cf.Future)


class Engine:
    """Online loop-closure detection with lifelong learning (see module docstring).

    ``params``: overrides of :data:`airloop_ros.params.PARAMS` (validated).
    ``on_candidate(Candidate)`` is called from the worker thread.
    ``logger``: anything with debug/info/warning/error (a logging.Logger or an
    rclpy logger).
    """

    def __init__(self, params: dict | None = None, on_candidate: Callable[[Candidate], None] | None = None,
                 logger=None, learner: LifelongLearner | None = None):
        self.p = validate(params or {})
        self.log = logger or logging.getLogger("airloop")
        self.on_candidate = on_candidate or (lambda c: None)
        self.stats = Stats()
        p = self.p
        if p["torch_threads"] > 0:
            torch.set_num_threads(p["torch_threads"])
        self.input_size = (p["model.input_height"], p["model.input_width"])
        self.history = PoseHistory(p["odom.history_size"], p["odom.tolerance_s"], p["odom.max_gap_s"],
                                   p["odom.quat_tolerance"], p["odom.reset_backward_jump_s"])
        self.selector = KeyframeSelector(p["keyframes.min_distance_m"], p["keyframes.min_rotation_deg"],
                                         p["keyframes.max_interval_s"], p["keyframes.min_interval_s"])
        self._frames = DropOldestQueue(p["image.queue_size"])
        self._pushes = DropOldestQueue(p["training.queue_size"])
        self._cmd_lock = threading.Lock()
        self._commands: list[_Command] = []
        self._wake = threading.Condition()  # trainer wake-ups (push, command, stop)
        self._stop = threading.Event()
        self._env = p["environment.initial"]  # environment new frames are tagged with
        self._worker_env = self._env  # environment of the worker's last frame
        self._env_keyframes = 0  # keyframes in it (auto environments)
        self._auto_env_count = 0
        self._last_image_stamp: float | None = None
        self.training_error: str | None = None
        self.last_losses: dict[str, float] = {}

        self.learner = learner if learner is not None else self._new_learner()
        self.db = KeyframeDatabase(p["model.dim"], p["retrieval.within_environment"],
                                   p["reembed.thumbnail_quality"], keep_thumbnails=p["reembed.enabled"])
        # Guards db, _query and the learner/database swap of a load (re-entrant: a
        # load holds it while replacing both).
        self._db_lock = threading.RLock()
        state = p["state_path"]
        if state and p["load_on_start"] and os.path.exists(state):
            # A bad file is an error the operator must see: refuse to start rather than
            # autosave over it.
            self._load_now(state)
            self.log.info(f"loaded state {state} (model version {self.learner_version()})")
        snap = self._make_snapshot()
        self._query = snap  # guarded by db.lock
        self._latest = snap  # newest snapshot from the trainer
        # A loaded database made by an older model than the loaded learner: re-embed first thing.
        self._reembed_force = bool(len(self.db) and self.db.version != snap.version and p["reembed.enabled"])
        self._reembed_cond = threading.Condition()
        self._last_save_mono = time.monotonic()
        self._saved_marker = (self.learner_version(), len(self.db))
        self._threads: list[threading.Thread] = []

    # ================================================================ learner adapter
    def _model_cfg(self) -> dict:
        p = self.p
        return dict(backbone=p["model.backbone"], dim=p["model.dim"], input_size=self.input_size,
                    imagenet_norm=p["model.imagenet_norm"], freeze_stages=p["model.freeze_stages"])

    def _labeler(self) -> PoseLabeler:
        p = self.p
        return PoseLabeler(p["labels.pos_dist_m"], p["labels.pos_yaw_deg"],
                           p["labels.neg_dist_m"], p["labels.neg_yaw_deg"])

    def _new_learner(self) -> LifelongLearner:
        p = self.p
        model_cfg = self._model_cfg()
        if p["model.weights"]:
            model_cfg["weights"] = p["model.weights"]
        model_cfg["device"] = p["model.device"]
        return LifelongLearner(
            model_cfg, method=p["training.method"], memory_capacity=p["training.memory_capacity"],
            labeler=self._labeler(), lr=p["training.lr"], momentum=p["training.momentum"],
            triplets_per_step=p["training.triplets_per_step"], min_frames=p["training.min_frames"],
            seed=p["training.seed"], reset_memory_per_env=p["training.reset_memory_per_env"],
            store=p["training.store"], variant=p["training.variant"], bn_mode=p["model.bn_mode"])

    def learner_version(self) -> int:
        return int(self.learner.version)

    def _make_snapshot(self) -> _Snapshot:
        model, version = self.learner.snapshot_model()  # eval mode, no gradients, consistent with version
        return _Snapshot(int(version), model)

    @property
    def _learner_env(self) -> str | None:
        return self.learner.env_name if self.learner.env_active else None

    def _begin_env_now(self, name: str) -> None:
        """Consolidate the learner's active environment (if any) and start ``name``."""
        prev = self._learner_env
        self.learner.begin_environment(name)
        self.stats.count("environments")
        if prev is None:
            self.log.info(f"learning environment {name!r}")
        else:
            self.log.info(f"environment {prev!r} consolidated; now learning {name!r}")

    def _embed(self, snap: _Snapshot, frames: np.ndarray) -> np.ndarray:
        x = frames_to_tensor(frames, self.input_size)
        dev = next(snap.model.parameters()).device
        with torch.inference_mode():
            return snap.model(x.to(dev)).float().cpu().numpy()

    # ================================================================ inputs (callbacks)
    def drop(self, reason: str, detail: str = "") -> None:
        """Count a dropped/rejected input; WARN the first time a reason occurs."""
        if self.stats.drop(reason):
            self.log.warning(f"dropping input ({reason}): {detail} [further drops of this kind only counted]")

    def submit_pose(self, stamp_ns: int, pose) -> bool:
        """Odometry sample (world <- body). False when rejected (counted)."""
        self.stats.count("odom")
        try:
            if self.history.add(stamp_ns * 1e-9, pose):
                self.stats.count("odom_resets")
                self.log.warning(f"odometry jumped back to {stamp_ns * 1e-9:.3f} s: pose history reset")
            return True
        except PoseRejected as exc:
            self.drop(exc.reason, str(exc))
        except ValueError as exc:
            self.drop("pose_invalid", str(exc))
        return False

    def reject_image(self, reason: str, detail: str) -> None:
        """An image message that did not decode (counted as received, then dropped)."""
        self.stats.count("images")
        self.drop(reason, detail)

    def submit_image(self, stamp_ns: int, frame_id: str, rgb: np.ndarray) -> bool:
        """Decoded RGB frame; resized here so queues hold model-size frames only."""
        self.stats.count("images")
        stamp = stamp_ns * 1e-9
        last = self._last_image_stamp
        if last is not None and stamp <= last:
            jump = self.p["odom.reset_backward_jump_s"]
            if not (jump > 0 and last - stamp >= jump):
                self.drop("image_time_backwards", f"stamp {stamp:.9f} <= previous {last:.9f}")
                return False
        self._last_image_stamp = stamp
        small = resize_rgb(rgb, self.input_size)
        dropped = self._frames.put(_Frame(int(stamp_ns), frame_id, small, self._env, time.monotonic()))
        if dropped is not None:
            self.drop("image_queue_full", "frames arrive faster than the worker describes them")
        return True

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
        if not isinstance(name, str) or not name.strip():
            raise ValueError("environment name must be a non-empty string")
        prev = self._env
        if name == prev:
            return {"previous": prev, "model_version": self.learner_version(), "unchanged": True}
        self._env = name
        self.stats.count("environment_switches")
        return {"previous": prev, "model_version": self.learner_version(), "unchanged": False}

    @property
    def environment(self) -> str:
        return self._env

    # ================================================================ services
    def _call_trainer(self, fn: Callable, wait_s: float):
        cmd = _Command(fn)
        with self._cmd_lock:
            self._commands.append(cmd)
        with self._wake:
            self._wake.notify_all()
        return cmd.future.result(timeout=wait_s)

    def save_state(self, path: str = "", include_memory: bool = False, wait_s: float = 120.0) -> dict:
        """Learner state to ``path`` (default state_path) + keyframe database beside it."""
        path = path or self.p["state_path"]
        if not path:
            raise ValueError("no path given and the state_path parameter is empty")
        return self._call_trainer(lambda: self._save_now(path, include_memory), wait_s)

    def load_state(self, path: str = "", wait_s: float = 120.0) -> dict:
        path = path or self.p["state_path"]
        if not path:
            raise ValueError("no path given and the state_path parameter is empty")
        return self._call_trainer(lambda: self._load_and_publish(path), wait_s)

    def _save_now(self, path: str, include_memory: bool) -> dict:
        folder = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"folder for state file {path} does not exist: {folder}")
        version = self.learner_version()
        self.learner.save(path, include_memory=include_memory)
        with self._db_lock:
            arrays = self.db.state_arrays(extra={"next_keyframe_id": self.selector.next_id,
                                                 "environment": self._learner_env or ""})
        KeyframeDatabase.write_arrays(sidecar_path(path), arrays)
        self._saved_marker = (version, len(arrays["ids"]))
        self.stats.count("saves")
        return {"path": path, "model_version": version}

    def _load_now(self, path: str) -> None:
        """Replace learner (+ database when its file exists); nothing changes on error."""
        # The node's labeler parameters win over the file's (they may have been retuned);
        # another backbone / dim / input size than configured is refused.
        learner = LifelongLearner.load(path, labeler=self._labeler(), expect_model_cfg=self._model_cfg(),
                                       device=self.p["model.device"])
        db, extra = None, {}
        side = sidecar_path(path)
        if os.path.exists(side):
            db, extra = KeyframeDatabase.load(side, self.p["retrieval.within_environment"],
                                              self.p["reembed.thumbnail_quality"], self.p["reembed.enabled"])
            if db.dim != self.p["model.dim"]:
                raise ValueError(f"keyframe database {side} has dim {db.dim}, model.dim is {self.p['model.dim']}")
        self.learner = learner
        if db is not None:
            self.db = db
            self.selector.load_state_dict({"next_id": int(extra.get("next_keyframe_id", 0))})
        if self._learner_env:
            self._env = self._learner_env

    def _load_and_publish(self, path: str) -> dict:
        with self._db_lock:  # the worker must not see a half-swapped learner/database pair
            self._load_now(path)
            snap = self._make_snapshot()
            self._latest = snap
            self._query = snap
            if len(self.db) and self.db.version != snap.version and self.p["reembed.enabled"]:
                self._reembed_force = True
        self.training_error = None
        self._saved_marker = (snap.version, len(self.db))
        with self._reembed_cond:
            self._reembed_cond.notify_all()
        self.stats.count("loads")
        return {"model_version": snap.version, "path": path}

    # ================================================================ threads
    def start(self) -> None:
        if self._threads:
            raise RuntimeError("engine already started")
        self._threads = [threading.Thread(target=self._guard(self._worker_loop), name="airloop-worker", daemon=True),
                         threading.Thread(target=self._guard(self._trainer_loop), name="airloop-trainer", daemon=True)]
        if self.p["reembed.enabled"]:
            self._threads.append(threading.Thread(target=self._guard(self._reembed_loop), name="airloop-reembed",
                                                  daemon=True))
        for t in self._threads:
            t.start()

    def stop(self, timeout_s: float = 30.0, final_save: bool = True) -> None:
        """Stop the threads; with autosave configured, save once more if anything changed."""
        self._stop.set()
        self._frames.close()
        self._pushes.close()
        with self._wake:
            self._wake.notify_all()
        with self._reembed_cond:
            self._reembed_cond.notify_all()
        for t in self._threads:
            t.join(timeout_s)
        with self._cmd_lock:
            for cmd in self._commands:
                cmd.future.set_exception(RuntimeError("engine stopped"))
            self._commands.clear()
        path = self.p["state_path"]
        if (final_save and path and self.p["autosave_period_s"] > 0
                and (self.learner_version(), len(self.db)) != self._saved_marker
                and not any(t.is_alive() for t in self._threads)):
            try:
                self._save_now(path, self.p["autosave_include_memory"])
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

    # ---------------------------------------------------------------- worker
    def _worker_loop(self) -> None:
        while not self._stop.is_set():
            item = self._frames.get(timeout=0.5)
            if item is None:
                continue
            try:
                self._process(item)
            except Exception as exc:  # one bad frame must not stop retrieval
                self.drop("processing_error", f"{type(exc).__name__}: {exc}")
                self.log.debug(traceback.format_exc())
            finally:
                self.stats.count("frames_processed")

    def _pose_for(self, f: _Frame):
        """Pose at the frame's stamp; waits (up to odom.wait_s since arrival) for odometry to pass it.

        Waiting even when the newest sample is within tolerance: interpolating
        with the next sample beats taking the previous one. Without any odometry
        yet there is nothing to wait for (camera-only use).
        """
        stamp = f.stamp_ns * 1e-9
        latest = self.history.latest_stamp
        if latest is not None and stamp > latest:
            remaining = self.p["odom.wait_s"] - (time.monotonic() - f.t_enqueue)
            if remaining > 0:
                self.history.wait_until(stamp, remaining)
        return self.history.lookup(stamp).pose

    def _process(self, f: _Frame) -> None:
        if f.env != self._worker_env:
            self._worker_env, self._env_keyframes = f.env, 0
        pose = self._pose_for(f)
        if pose is None:
            self.stats.count("frames_without_pose")
        stamp = f.stamp_ns * 1e-9
        last = self.selector.last_stamp
        if last is not None and stamp < last:
            self.selector.reset()  # time jumped back (accepted as a restart by submit_image)
        kid = self.selector.consider(stamp, pose)
        if kid is None:
            return
        if not self.p["reembed.enabled"] and self._latest is not self._query:
            with self._db_lock:
                self._query = self._latest
        p = self.p
        jpeg, seen = None, f.rgb
        if self.db.keep_thumbnails:
            jpeg, seen = self.db.make_thumbnail(f.rgb)
        with self._db_lock:
            snap = self._query
            desc = self._embed(snap, seen[None])[0]
            matches = self.db.query(desc, f.env, stamp, p["retrieval.max_candidates"],
                                    p["retrieval.min_similarity"], p["retrieval.exclude_recent_s"],
                                    p["retrieval.exclude_recent_keyframes"])
            records = [self.db.record(m.id) for m in matches]
            self.db.add(kid, f.stamp_ns, f.env, pose, f.frame_id, desc, snap.version, None, jpeg)
            db_size = len(self.db)
        self.stats.count("keyframes")
        self.stats.set("database_size", db_size)
        for m, rec in zip(matches, records):
            c = Candidate(kid, f.stamp_ns, f.frame_id, pose, m.id, rec.stamp_ns, rec.pose, float(m.similarity),
                          f.env, snap.version, time.monotonic() - f.t_enqueue)
            self.stats.count("candidates")
            self.on_candidate(c)
        if pose is not None and p["training.enabled"]:
            meta = FrameMeta(id=kid, stamp=stamp, env=f.env, pose=pose)
            if self._pushes.put((f.rgb, meta)) is not None:
                self.drop("memory_queue_full", "training falls behind the keyframe rate")
            with self._wake:
                self._wake.notify_all()
        self._env_keyframes += 1
        n = p["environment.auto_every_keyframes"]
        if n > 0 and self._env_keyframes >= n:
            self._auto_env_count += 1
            base = p["environment.initial"]
            self.begin_environment(f"{base}_{self._auto_env_count}")

    # ---------------------------------------------------------------- trainer
    def _run_commands(self) -> None:
        with self._cmd_lock:
            cmds, self._commands = self._commands, []
        for cmd in cmds:
            try:
                cmd.future.set_result(cmd.fn())
            except Exception as exc:
                cmd.future.set_exception(exc)

    def _drain_pushes(self) -> None:
        for frame, meta in self._pushes.drain():
            try:
                if self._learner_env != meta.env:
                    self._begin_env_now(meta.env)
                self.learner.push(frame, meta)
                self.stats.count("memory_pushes")
            except Exception as exc:
                self.drop("memory_push_error", f"{type(exc).__name__}: {exc}")

    def _trainer_loop(self) -> None:
        p = self.p
        min_period = 1.0 / p["training.max_steps_per_s"] if p["training.max_steps_per_s"] > 0 else 0.0
        last_step = 0.0
        while not self._stop.is_set():
            self._run_commands()
            self._drain_pushes()
            self._autosave()
            idle = True
            if p["training.enabled"] and self.training_error is None:
                wait = last_step + min_period - time.monotonic()
                if wait <= 0:
                    last_step = time.monotonic()
                    try:
                        out = self.learner.step()
                    except Exception as exc:
                        self.training_error = f"{type(exc).__name__}: {exc}"
                        self.log.error(f"training step failed; training stopped, retrieval continues with model "
                                       f"version {self._query.version}:\n{traceback.format_exc()}")
                        out = None
                    if out is not None:
                        idle = False
                        self.stats.count("train_steps")
                        self.last_losses = {k: float(v) for k, v in out.items()}
                        v = self.learner_version()
                        # relative to the newest snapshot (a load replaces it with the loaded model's)
                        if v - self._latest.version >= p["training.snapshot_every_steps"]:
                            self._latest = self._make_snapshot()
                            self.stats.count("snapshots")
                            with self._reembed_cond:
                                self._reembed_cond.notify_all()
            if idle:
                with self._wake:
                    self._wake.wait(timeout=0.2 if min_period == 0 else max(0.01, min(0.2, min_period)))

    def _autosave(self) -> None:
        period = self.p["autosave_period_s"]
        path = self.p["state_path"]
        if not path or period <= 0 or time.monotonic() - self._last_save_mono < period:
            return
        self._last_save_mono = time.monotonic()
        if (self.learner_version(), len(self.db)) == self._saved_marker:
            return  # nothing new since the last save
        try:
            self._save_now(path, self.p["autosave_include_memory"])
            self.log.info(f"autosaved state to {path} (model version {self._saved_marker[0]})")
        except Exception as exc:
            self.drop("autosave_error", f"{type(exc).__name__}: {exc}")

    # ---------------------------------------------------------------- re-embedder
    def _reembed_due(self) -> bool:
        latest = self._latest
        with self._db_lock:
            if self._reembed_force:
                return True
            return latest.version - self.db.version >= self.p["reembed.min_version_delta"] and latest is not self._query

    def _reembed_loop(self) -> None:
        while not self._stop.is_set():
            with self._reembed_cond:
                self._reembed_cond.wait_for(lambda: self._stop.is_set() or self._reembed_due(), timeout=1.0)
            if self._stop.is_set():
                return
            if not self._reembed_due():
                continue
            self.reembed_now(self._latest)

    def reembed_now(self, snap: _Snapshot | None = None) -> bool:
        """Re-embed the whole database with ``snap`` (default the newest) and make it the query model.

        Embeds in ``reembed.batch_size`` chunks outside the database lock (retrieval
        goes on with the old model meanwhile), then catches up the keyframes added
        in the meantime the same way, and only when fewer than one chunk is left
        takes the lock to finish and swap descriptors and query model at once.
        """
        snap = snap or self._latest
        t0 = time.monotonic()
        with self._db_lock:
            db = self.db
            self._reembed_force = False
            if not len(db) or not db.can_reembed():
                self._query = snap
                db.version = snap.version if not len(db) else db.version
                return False
        bs = self.p["reembed.batch_size"]
        done: dict[str, list[np.ndarray]] = {}
        n_done: dict[str, int] = {}

        def todo(layout):
            return {k: ids[n_done.get(k, 0):] for k, ids in layout.items() if len(ids) > n_done.get(k, 0)}

        while True:
            with self._db_lock:
                if self.db is not db:
                    return False  # a load replaced the database meanwhile: this work is stale
                left = todo(db.layout())
                if sum(len(v) for v in left.values()) <= bs:
                    for key, ids in left.items():  # the last few, under the lock
                        done.setdefault(key, []).append(self._embed(snap, db.thumbnails(ids)))
                        n_done[key] = n_done.get(key, 0) + len(ids)
                    out = {k: np.concatenate(v) for k, v in done.items()}
                    db.replace_descriptors(out, snap.version)
                    self._query = snap
                    break
            for key, ids in left.items():
                for i in range(0, len(ids), bs):
                    if self._stop.is_set():
                        return False
                    with self._db_lock:
                        if self.db is not db:
                            return False
                        thumbs = db.thumbnails(ids[i:i + bs])
                    done.setdefault(key, []).append(self._embed(snap, thumbs))
                    n_done[key] = n_done.get(key, 0) + len(thumbs)
        dt = time.monotonic() - t0
        n = sum(n_done.values())
        self.stats.count("reembeds")
        self.stats.set("last_reembed_s", dt)
        self.stats.set("last_reembed_keyframes", n)
        self.log.debug(f"re-embedded {n} keyframes with model version {snap.version} in {dt:.2f} s")
        return True

    # ================================================================ status
    def status(self) -> dict:
        """One consistent view for diagnostics and tests."""
        snap = self.stats.snapshot()
        mem = _memory_fill(self.learner)
        with self._db_lock:
            db_size, db_version, thumbs = len(self.db), self.db.version, self.db.thumbnail_bytes()
            query_version = self._query.version
        return {
            "counts": snap["counts"],
            "drops": snap["drops"],
            "rates": snap["rates"],
            "values": snap["values"],
            "environment": self._env,
            "learner_environment": self._learner_env,
            "model_version": self.learner_version(),
            "query_model_version": query_version,
            "database_version": db_version,
            "database_size": db_size,
            "thumbnail_bytes": thumbs,
            "memory_fill": mem,
            "memory_capacity": self.p["training.memory_capacity"],
            "training_enabled": self.p["training.enabled"],
            "training_error": self.training_error,
            "last_losses": dict(self.last_losses),
            "image_queue": len(self._frames),
            "memory_queue": len(self._pushes),
            "threads": self.alive(),
            "next_keyframe_id": self.selector.next_id,
        }


def _memory_fill(learner) -> int:
    return int(len(learner.memory))
