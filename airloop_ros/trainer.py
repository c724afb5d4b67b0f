"""The trainer thread: owns the :class:`LifelongLearner`; memory, steps, snapshots, commands, autosave.

Each round: run the queued commands (save / load, called from service
threads through :meth:`Trainer.call`), move the worker's keyframes into the
learner's memory (starting the keyframe's environment there first when it is
a new one, which consolidates the previous environment), autosave when due,
and run ``step()`` whenever the memory yields triplets. Every
``training.snapshot_every_steps`` steps the weights are copied into a new
inference :class:`~airloop_ros.records.Snapshot` (:attr:`Trainer.latest`) and
the re-embedder is woken. An exception in ``step()`` stops training
(``training_error``, traceback logged once); retrieval goes on with the last
snapshot; a successful load restarts it.

State, under the one condition ``wake`` (its lock guards the command list;
waiting on it is how the thread idles): the learner, the newest snapshot, the
error and last losses, the autosave bookkeeping. Only this thread changes them
once started (a load runs here too), so other threads read them without the
lock, as single reference reads.

A node state is a file (:func:`write_state`): a checkpoint
(:mod:`airloop_core.checkpoint`: header, sha256, pickle-free payload) holding
``{'kind': 'airloop_node_state', 'format', 'learner': <learner state>,
'database': <the database's named arrays>}``, written atomically, plus the
keyframe store beside it that the arrays commit a prefix of
(:mod:`airloop_ros.keyframe_store`: thumbnails and features). A save makes the
store durable first and writes the file last, so it leaves the previous state
or the new one, never half of one; the state's other stores (and
temporaries a killed save left) are removed after a save or load, or at start
when no state exists yet. Older states (blobs inside the file, or a learner
checkpoint with a ``.keyframes.npz`` sidecar beside it) still load.

Where states may go (:func:`resolve_state_path`): inside ``state.directory``
(default: the folder of ``state_path``, else ``~/.ros/airloop``) unless
``state.allow_any_path``; an existing file that is not an AirLoop checkpoint is
never overwritten. What a state may change (:func:`config_differences`): a
file whose learner settings (method, memory capacity, store, ...) differ from
the node's parameters is refused unless ``state.adopt_config``, which takes
the file's, logs them and writes them into the parameters the status reports;
another model configuration is always refused (the node was built for its own).
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import threading
import time
import traceback
from typing import Callable, NamedTuple

import numpy as np
import torch

from airloop_core.atomic import remove_stale_temporaries
from airloop_core.checkpoint import is_checkpoint, load_checkpoint, save_checkpoint
from airloop_core.learner import LifelongLearner
from airloop_core.memory import PoseLabeler

from .allocator import trim
from .database import KeyframeDatabase
from .keyframe_store import KeyframeStore, remove_unreferenced
from .keyframes import KeyframeSelector
from .params import PARAMS, learner_config
from .queues import DropOldestQueue
from .records import Command, Snapshot, sidecar_path
from .retrieval import RetrievalState
from .stats import Stats

__all__ = ["LoadedState", "STATE_KIND", "Trainer", "config_differences", "labeler_from_params",
           "learner_from_params", "make_snapshot", "model_cfg_from_params", "read_state", "resolve_state_path",
           "state_directory", "state_file", "write_state"]

STATE_KIND = "airloop_node_state"
STATE_FORMAT = 1
DEFAULT_STATE_DIRECTORY = "~/.ros/airloop"
# Learner parameters a state must agree on (or adopt); the seed only shapes a fresh start.
_COMPARED = tuple(s for s in PARAMS if s.learner_field and s.learner_field != "seed")


# ---------------------------------------------------------------- learner from the node's parameters
def model_cfg_from_params(p: dict) -> dict:
    return dict(backbone=p["model.backbone"], dim=p["model.dim"],
                input_size=(p["model.input_height"], p["model.input_width"]),
                imagenet_norm=p["model.imagenet_norm"], freeze_stages=p["model.freeze_stages"])


def labeler_from_params(p: dict) -> PoseLabeler:
    return PoseLabeler(p["labels.pos_dist_m"], p["labels.pos_yaw_deg"], p["labels.neg_dist_m"],
                       p["labels.neg_yaw_deg"])


def learner_from_params(p: dict) -> LifelongLearner:
    model_cfg = model_cfg_from_params(p)
    if p["model.weights"]:
        model_cfg["weights"] = p["model.weights"]
    model_cfg["device"] = p["model.device"]
    # every learner setting through params.learner_config: one mapping from parameters to the learner
    return LifelongLearner(model_cfg, learner_config(p), labeler=labeler_from_params(p))


def make_snapshot(learner: LifelongLearner) -> Snapshot:
    model, version = learner.snapshot_model()  # eval mode, no gradients, consistent with version
    return Snapshot(int(version), model)


class LoadedState(NamedTuple):
    learner: LifelongLearner
    db: KeyframeDatabase | None  # None: an old learner file without a keyframe database beside it
    next_keyframe_id: int
    adopted: dict  # parameter -> (node's value, file's value) taken from the file (state.adopt_config)


# ---------------------------------------------------------------- where states live
def state_file(p: dict) -> str:
    """``state_path`` made absolute (relative: inside ``state.directory`` when set, else the working folder)."""
    sp = os.path.expanduser(p["state_path"])
    if not sp:
        return ""
    base = os.path.expanduser(p["state.directory"]) if p["state.directory"] else os.getcwd()
    return os.path.abspath(os.path.join(base, sp))


def state_directory(p: dict) -> str:
    """The folder saves and loads are confined to (absolute)."""
    if p["state.directory"]:
        return os.path.abspath(os.path.expanduser(p["state.directory"]))
    if p["state_path"]:
        return os.path.dirname(state_file(p))
    return os.path.abspath(os.path.expanduser(DEFAULT_STATE_DIRECTORY))


def resolve_state_path(p: dict, path: str) -> str:
    """Absolute path of a save / load target (empty: ``state_path``); ValueError when it leaves the
    state directory.

    Relative paths resolve inside the state directory; symlinks are resolved
    before the check, so a link inside pointing outside is refused too.
    """
    if not path or path == p["state_path"]:
        full = state_file(p)
        if not full:
            raise ValueError("no state path given and the state_path parameter is empty")
    else:
        full = os.path.abspath(os.path.join(state_directory(p), os.path.expanduser(path)))
    base = state_directory(p)
    if p["state.allow_any_path"]:
        return full
    real_base, real = os.path.realpath(base), os.path.realpath(full)
    if os.path.commonpath([real_base, real]) != real_base or real == real_base:
        raise ValueError(f"state path {path!r} resolves to {real}, outside the state directory {real_base} "
                         f"(parameter state.directory; state.allow_any_path=true permits any path)")
    return full


def _check_overwritable(path: str) -> None:
    if os.path.lexists(path) and not is_checkpoint(path):
        raise ValueError(f"refusing to overwrite {path}: it exists and is not an AirLoop state or checkpoint "
                         f"(no AirLoop header)")


# ---------------------------------------------------------------- the state file
def write_state(path: str, learner_state: dict, database_arrays: dict) -> None:
    """One atomic file holding both parts (see module docstring).

    The descriptors (the one large array: 1e5 x dim float32) go in as a tensor
    over the same memory, which the checkpoint stores as it is, where an array
    is copied into and out of a byte tensor; the database reads either back.
    """
    arrays = dict(database_arrays)
    d = arrays.get("descriptors")
    if isinstance(d, np.ndarray) and d.dtype == np.float32:
        arrays["descriptors"] = torch.from_numpy(np.ascontiguousarray(d))
    save_checkpoint(path, {"kind": STATE_KIND, "format": STATE_FORMAT, "learner": learner_state,
                           "database": arrays})


def config_differences(file_cfg: dict, p: dict) -> tuple[list[str], dict]:
    """(model config differences, learner parameter -> (node's value, file's value)) of a state's config."""
    want = {k: (tuple(v) if isinstance(v, list) else v) for k, v in model_cfg_from_params(p).items()}
    got = {k: (tuple(v) if isinstance(v, list) else v) for k, v in (file_cfg.get("model") or {}).items()}
    model = [f"model {k}: file {got.get(k)!r}, node {want[k]!r}" for k in sorted(want) if got.get(k) != want[k]]
    learner = {}
    for spec in _COMPARED:
        mine = p[spec.name]
        theirs = file_cfg.get(spec.learner_field, "train" if spec.learner_field == "bn_mode" else None)
        same = (theirs == mine if not isinstance(mine, float) or not isinstance(theirs, (int, float))
                else float(theirs) == float(mine))
        if not same:
            learner[spec.name] = (mine, theirs)
    return model, learner


def read_state(path: str, p: dict) -> LoadedState:
    """A node state file (or an older learner file + sidecar), checked against the node's parameters ``p``.

    ValueError naming the keys when the file's model configuration differs from
    the node's, or its learner settings do and ``state.adopt_config`` is off.
    """
    source = f"state {path}"
    state = load_checkpoint(path)
    if state.get("kind") == STATE_KIND:
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"{source} has state format {state.get('format')!r}, expected {STATE_FORMAT}")
        learner_state, arrays, side = state.get("learner"), state.get("database"), None
        if not isinstance(learner_state, dict) or not isinstance(arrays, dict):
            raise ValueError(f"{source} lacks its learner or database part")
    else:  # before one-file states: a learner checkpoint, its database in a sidecar (if any)
        learner_state, arrays, side = state, None, sidecar_path(path)
    cfg = learner_state.get("config")
    if not isinstance(cfg, dict):
        raise ValueError(f"{source} has no learner config")
    model_diffs, learner_diffs = config_differences(cfg, p)
    if model_diffs:
        raise ValueError(f"{source} was made with another model configuration than this node's: "
                         + "; ".join(model_diffs) + " (restart the node with the file's model parameters)")
    if learner_diffs and not p["state.adopt_config"]:
        raise ValueError(f"{source} differs from this node's parameters: "
                         + "; ".join(f"{k}: file {f!r}, node {n!r}" for k, (n, f) in learner_diffs.items())
                         + " (set state.adopt_config=true to take the file's)")
    # The node's labeler parameters win over the file's (they may have been retuned).
    learner = LifelongLearner.from_state(learner_state, source, labeler=labeler_from_params(p),
                                         expect_model_cfg=model_cfg_from_params(p), device=p["model.device"])
    db, extra = None, {}
    db_args = (p["retrieval.within_environment"], p["reembed.thumbnail_quality"], p["reembed.enabled"])
    if arrays is not None:
        db, extra = KeyframeDatabase.from_arrays(arrays, source, *db_args, state_path=path)
    elif os.path.exists(side):
        db, extra = KeyframeDatabase.load(side, *db_args)
    if db is not None and db.dim != p["model.dim"]:
        raise ValueError(f"keyframe database of {source} has dim {db.dim}, model.dim is {p['model.dim']}")
    return LoadedState(learner, db, int(extra.get("next_keyframe_id", 0)), learner_diffs)


class Trainer:
    """``run()`` is the thread body, until ``stop`` is set (see module docstring).

    Callables: ``set_environment(name)`` (admission takes a loaded state's
    environment), ``wake_reembedder()`` (a new snapshot or a load),
    ``drop(reason, detail)``.
    """

    def __init__(self, params: dict, learner: LifelongLearner, pushes: DropOldestQueue, retrieval: RetrievalState,
                 selector: KeyframeSelector, stats: Stats, log, set_environment: Callable[[str], None],
                 wake_reembedder: Callable[[], None], drop: Callable[[str, str], None],
                 stop: threading.Event, busy: Callable[[], bool] | None = None):
        self.p = params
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
        # True while retrieval or verification has work queued: no step starts then (they come first
        # on a small CPU; training takes the idle time)
        self.busy = busy or (lambda: False)
        self.wake = threading.Condition()  # pushes, commands, stop
        self._commands: list[Command] = []
        self.latest: Snapshot = retrieval.query  # newest snapshot
        self.training_error: str | None = None
        self.last_losses: dict[str, float] = {}
        # steps owed by stored keyframes (training.steps_per_keyframe); trainer thread only
        self.step_credit = 0.0
        self._last_save_mono = time.monotonic()
        self._saved_marker = (self.version, len(retrieval.db))
        own = state_file(params)
        if own and not os.path.exists(own):
            # no state yet: what a killed earlier run left of one (stores, temporaries) is nobody's
            remove_unreferenced(own, None)
            remove_stale_temporaries(own)
            db = retrieval.db
            if not len(db) and not db.has_store() and os.path.isdir(os.path.dirname(own)):
                db.use_store(KeyframeStore.create(own))  # beside the state from the start: no copy at the first save

    # ---------------------------------------------------------------- views
    @property
    def version(self) -> int:
        return int(self.learner.version)

    @property
    def learner_env(self) -> str | None:
        return self.learner.env_name if self.learner.env_active else None

    def memory_fill(self) -> int:
        return int(len(self.learner.memory))

    def unsaved(self) -> bool:
        return (self.version, len(self.retrieval.db)) != self._saved_marker

    # ---------------------------------------------------------------- commands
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

    # ---------------------------------------------------------------- save / load
    def save(self, path: str, include_memory: bool) -> dict:
        """Learner + keyframe database to one state file (inside the state directory); all or nothing."""
        target = resolve_state_path(self.p, path)
        folder = os.path.dirname(target)
        if folder == state_directory(self.p):
            os.makedirs(folder, mode=0o700, exist_ok=True)  # the state directory itself may be new
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"folder for state file {path} does not exist: {folder}")
        _check_overwritable(target)
        version = self.version
        learner_state = self.learner.state_dict(include_memory=include_memory)
        r = self.retrieval
        with r.lock:
            db = r.db
            arrays = db.state_arrays(extra={"next_keyframe_id": self.selector.next_id,
                                            "environment": self.learner_env or ""})
        # The store first (durable, outside the lock: appends go on past the committed length), then
        # the state file that commits it; the state's other stores go only once it is in place.
        length = int(arrays["store_length"])
        store = db.persist_store(target, length)
        arrays["store_id"] = np.array(store.id)
        try:
            write_state(target, learner_state, arrays)
        except BaseException:
            if store is not db.store:
                store.close()
            raise
        with r.lock:
            if r.db is db:
                db.continue_in(store, length)  # a copy: later keyframes go into it too
        remove_unreferenced(target, store.id)
        self._saved_marker = (version, len(arrays["ids"]))
        self.stats.count("saves")
        return {"path": target, "model_version": version}

    def install(self, path: str) -> Snapshot:
        """Replace learner (+ database when the state has one) by ``path``'s; nothing changes on error."""
        r = self.retrieval
        path = resolve_state_path(self.p, path)
        with r.lock:  # the worker must not see a half-swapped learner/database pair
            state = read_state(path, self.p)
            self.learner = state.learner
            db = r.db
            if state.db is not None:
                db = state.db
                self.selector.load_state_dict({"next_id": state.next_keyframe_id})
            if self.learner_env:
                self.set_environment(self.learner_env)
            snap = make_snapshot(self.learner)
            self.latest = snap
            old = r.db
            r.install(db, snap)
            if old is not db and old.has_store() and (not db.has_store() or old.store is not db.store):
                old.close_store()  # no part reads the replaced database any more (all go through r.db)
        if state.db is not None and state.db.has_store() and state.db.store.path is not None:
            remove_unreferenced(path, state.db.store.id)
        if state.adopted:
            for name, (_, theirs) in state.adopted.items():
                self.p[name] = theirs  # the parameters the status and diagnostics report
            text = "; ".join(f"{k}: {n!r} -> {f!r}" for k, (n, f) in state.adopted.items())
            self.stats.set("state_adopted", text)
            self.log.warning(f"state {path}: adopted the file's settings (state.adopt_config): {text}")
        self._saved_marker = (snap.version, len(db))
        return snap

    def load(self, path: str) -> dict:
        """:meth:`install`, then training restarts and the re-embedder looks at the new pair."""
        snap = self.install(path)
        self.training_error = None
        self.wake_reembedder()
        self.stats.count("loads")
        return {"model_version": snap.version, "path": resolve_state_path(self.p, path)}

    def _autosave(self) -> None:
        period = self.p["autosave_period_s"]
        path = self.p["state_path"]
        if not path or period <= 0 or time.monotonic() - self._last_save_mono < period:
            return
        self._last_save_mono = time.monotonic()
        if not self.unsaved():
            return  # nothing new since the last save
        try:
            self.save(path, self.p["autosave_include_memory"])
            self.log.info(f"autosaved state to {path} (model version {self._saved_marker[0]})")
            trim()  # a save's temporaries are freed now: hand their pages back
        except Exception as exc:
            self.drop("autosave_error", f"{type(exc).__name__}: {exc}")

    # ---------------------------------------------------------------- training
    def _begin_env(self, name: str) -> None:
        """Consolidate the learner's active environment (if any) and start ``name``."""
        prev = self.learner_env
        self.learner.begin_environment(name)
        self.stats.count("environments")
        if prev is None:
            self.log.info(f"learning environment {name!r}")
        else:
            self.log.info(f"environment {prev!r} consolidated; now learning {name!r}")

    def _drain_pushes(self) -> None:
        for frame, meta, feats in self.pushes.drain():
            try:
                if self.learner_env != meta.env:
                    self._begin_env(meta.env)
                if feats is not None and self.learner.store == "features":
                    self.learner.push_features(feats, meta)  # the worker's trunk output: no second pass
                else:
                    self.learner.push(frame, meta)
                self.stats.count("memory_pushes")
                self.step_credit += self.p["training.steps_per_keyframe"]
            except Exception as exc:
                self.drop("memory_push_error", f"{type(exc).__name__}: {exc}")

    def _step(self) -> bool:
        """One training step; True when it ran (the memory yielded triplets)."""
        try:
            out = self.learner.step()
        except Exception as exc:
            self.training_error = f"{type(exc).__name__}: {exc}"
            self.log.error(f"training step failed; training stopped, retrieval continues with model "
                           f"version {self.retrieval.query.version}:\n{traceback.format_exc()}")
            return False
        if out is None:
            return False
        self.stats.count("train_steps")
        self.last_losses = {k: float(v) for k, v in out.items()}
        # relative to the newest snapshot (a load replaces it with the loaded model's)
        if self.version - self.latest.version >= self.p["training.snapshot_every_steps"]:
            self.latest = make_snapshot(self.learner)
            self.stats.count("snapshots")
            self.wake_reembedder()
        return True

    def run(self) -> None:
        p = self.p
        min_period = 1.0 / p["training.max_steps_per_s"] if p["training.max_steps_per_s"] > 0 else 0.0
        last_step = 0.0
        while not self.stop.is_set():
            self._drain_pushes()  # first: a command about a keyframe (a verified loop) finds it stored
            self._run_commands()
            self._autosave()
            idle = True
            per_keyframe = p["training.steps_per_keyframe"]
            if (p["training.enabled"] and self.training_error is None and not self.busy()
                    and (per_keyframe == 0 or self.step_credit >= 1)):
                if last_step + min_period - time.monotonic() <= 0:
                    last_step = time.monotonic()
                    if per_keyframe:
                        self.step_credit -= 1   # spent even when the memory cannot serve it yet, as in the benchmark
                        self.stats.count("train_steps_owed")
                    idle = not self._step()
            if idle:
                with self.wake:
                    self.wake.wait(timeout=0.02 if self.busy() else
                                   0.2 if min_period == 0 else max(0.01, min(0.2, min_period)))
