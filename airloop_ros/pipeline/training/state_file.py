"""The node's state file: where states may live, and what one holds.

A node state is a file (:func:`write_state`): a checkpoint
(:mod:`airloop_core.checkpoint`: header, sha256, pickle-free payload) holding
``{'kind': 'airloop_node_state', 'format', 'learner': <learner state>,
'database': <the database's named arrays>}``, written atomically, plus the
keyframe store beside it that the arrays commit a prefix of
(:mod:`airloop_ros.storage.keyframe_store`: thumbnails and features). The trainer
(:mod:`airloop_ros.pipeline.training.trainer`) saves the store first and this file last, so a save
leaves the previous state or the new one, never half of one. Older states
(blobs inside the file, or a learner checkpoint with a ``.keyframes.npz``
sidecar beside it) still load.

Where states may go (:func:`resolve_state_path`): inside ``state.directory``
(default: the folder of ``state_path``, else ``~/.ros/airloop``) unless
``state.allow_any_path``; an existing file that is not an AirLoop checkpoint is
never overwritten. What a state may change (:func:`config_differences`): a
file whose learner settings (method, memory capacity, store, ...) differ from
the node's parameters is refused unless ``state.adopt_config``, which takes
the file's; another model configuration is always refused (the node was built
for its own).
"""

from __future__ import annotations

import errno
import fcntl
import os
from typing import NamedTuple

import numpy as np
import torch

from airloop_core.checkpoint import is_checkpoint, load_checkpoint, save_checkpoint
from airloop_core.learner import LifelongLearner
from airloop_ros.pipeline.records import sidecar_path
from airloop_ros.settings import PARAMS, NodeConfig, StateConfig, node_config
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.pipeline.training.learner_setup import labeler, model_cfg

__all__ = ["DEFAULT_STATE_DIRECTORY", "LOCK_SUFFIX", "LoadedState", "STATE_FORMAT", "STATE_KIND", "StateInUse",
           "StateLock", "check_overwritable",
           "config_differences", "read_state", "resolve_state_path", "state_directory", "state_file",
           "write_state"]

STATE_KIND = "airloop_node_state"
# One node per state: ``<state file>.lock`` is locked (flock) for the node's lifetime and names its
# pid. The kernel drops the lock when the process dies, so a crash leaves nothing to clean up.
LOCK_SUFFIX = ".lock"
STATE_FORMAT = 1
DEFAULT_STATE_DIRECTORY = "~/.ros/airloop"
# Learner parameters a state must agree on (or adopt); the seed only shapes a fresh start, and the
# node's negative pool applies to any state (how triplets are drawn, not what the state holds).
_COMPARED = tuple(s for s in PARAMS if s.learner_field and s.learner_field not in ("seed", "negative_pool"))


class LoadedState(NamedTuple):
    learner: LifelongLearner
    db: KeyframeDatabase | None  # None: an old learner file without a keyframe database beside it
    next_keyframe_id: int
    adopted: dict  # parameter -> (node's value, file's value) taken from the file (state.adopt_config)


# ---------------------------------------------------------------- where states live
def state_file(state: StateConfig) -> str:
    """``state_path`` made absolute (relative: inside ``state.directory`` when set, else the working folder)."""
    sp = os.path.expanduser(state.path)
    if not sp:
        return ""
    base = os.path.expanduser(state.directory) if state.directory else os.getcwd()
    return os.path.abspath(os.path.join(base, sp))


def state_directory(state: StateConfig) -> str:
    """The folder saves and loads are confined to (absolute)."""
    if state.directory:
        return os.path.abspath(os.path.expanduser(state.directory))
    if state.path:
        return os.path.dirname(state_file(state))
    return os.path.abspath(os.path.expanduser(DEFAULT_STATE_DIRECTORY))


def resolve_state_path(state: StateConfig, path: str) -> str:
    """Absolute path of a save / load target (empty: ``state_path``); ValueError when it leaves the
    state directory.

    Relative paths resolve inside the state directory; symlinks are resolved
    before the check, so a link inside pointing outside is refused too.
    """
    if not path or path == state.path:
        full = state_file(state)
        if not full:
            raise ValueError("no state path given and the state_path parameter is empty")
    else:
        full = os.path.abspath(os.path.join(state_directory(state), os.path.expanduser(path)))
    base = state_directory(state)
    if state.allow_any_path:
        return full
    real_base, real = os.path.realpath(base), os.path.realpath(full)
    if os.path.commonpath([real_base, real]) != real_base or real == real_base:
        raise ValueError(f"state path {path!r} resolves to {real}, outside the state directory {real_base} "
                         f"(parameter state.directory; state.allow_any_path=true permits any path)")
    return full


class StateInUse(RuntimeError):
    """Another process holds the state directory's lock."""


class StateLock:
    """The lock of one state (its file and the keyframe store beside it), held from :meth:`acquire`
    until :meth:`release` (or the process ends): two nodes saving one state would each overwrite the
    other's keyframes. Nodes with states of their own may share a folder."""

    def __init__(self, state: str):
        self.path = state + LOCK_SUFFIX
        self._fd: int | None = None

    @classmethod
    def acquire(cls, state: str) -> "StateLock":
        """The state's lock; :class:`StateInUse` naming the holder's pid when another process has it."""
        lock = cls(state)
        os.makedirs(os.path.dirname(lock.path) or ".", exist_ok=True)
        fd = os.open(lock.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            holder = lock.holder()
            raise StateInUse(f"state {state} is in use by another AirLoop process "
                             f"(pid {holder if holder is not None else 'unknown'}, lock {lock.path}): one node per "
                             "state; give this one a state_path of its own") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        lock._fd = fd
        return lock

    def holder(self) -> int | None:
        """The pid written in the lock file (the holder's, while it is held)."""
        try:
            with open(self.path) as f:
                return int(f.read(32).strip() or "x")
        except (OSError, ValueError):
            return None

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    __del__ = release   # an engine dropped without stop() (tests, errors) still frees its folder


def check_overwritable(path: str) -> None:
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


def config_differences(file_cfg: dict, cfg: NodeConfig) -> tuple[list[str], dict]:
    """(model config differences, learner parameter -> (node's value, file's value)) of a state's config."""
    want = {k: (tuple(v) if isinstance(v, list) else v) for k, v in model_cfg(cfg.model).items()}
    got = {k: (tuple(v) if isinstance(v, list) else v) for k, v in (file_cfg.get("model") or {}).items()}
    model = [f"model {k}: file {got.get(k)!r}, node {want[k]!r}" for k in sorted(want) if got.get(k) != want[k]]
    learner = {}
    for spec in _COMPARED:
        mine = cfg.get(spec.name)
        theirs = file_cfg.get(spec.learner_field, "train" if spec.learner_field == "bn_mode" else None)
        same = (theirs == mine if not isinstance(mine, float) or not isinstance(theirs, (int, float))
                else float(theirs) == float(mine))
        if not same:
            learner[spec.name] = (mine, theirs)
    return model, learner


def read_state(path: str, cfg: NodeConfig | dict) -> LoadedState:
    """A node state file (or an older learner file + sidecar), checked against the node's configuration
    ``cfg`` (or its flat parameters, as benches pass them).

    ValueError naming the keys when the file's model configuration differs from
    the node's, or its learner settings do and ``state.adopt_config`` is off.
    """
    cfg = node_config(cfg)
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
    learner_cfg = learner_state.get("config")
    if not isinstance(learner_cfg, dict):
        raise ValueError(f"{source} has no learner config")
    model_diffs, learner_diffs = config_differences(learner_cfg, cfg)
    if model_diffs:
        raise ValueError(f"{source} was made with another model configuration than this node's: "
                         + "; ".join(model_diffs) + " (restart the node with the file's model parameters)")
    if learner_diffs and not cfg.state.adopt_config:
        raise ValueError(f"{source} differs from this node's parameters: "
                         + "; ".join(f"{k}: file {f!r}, node {n!r}" for k, (n, f) in learner_diffs.items())
                         + " (set state.adopt_config=true to take the file's)")
    # The node's labeler parameters win over the file's (they may have been retuned).
    learner = LifelongLearner.from_state(learner_state, source, labeler=labeler(cfg.labels),
                                         expect_model_cfg=model_cfg(cfg.model), device=cfg.model.device)
    learner.set_negative_pool(cfg.training.negative_pool)
    db, extra = None, {}
    db_args = (cfg.retrieval.within_environment, cfg.reembed.thumbnail_quality, cfg.reembed.enabled)
    if arrays is not None:
        db, extra = KeyframeDatabase.from_arrays(arrays, source, *db_args, state_path=path)
    elif os.path.exists(side):
        db, extra = KeyframeDatabase.load(side, *db_args)
    if db is not None and db.dim != cfg.model.dim:
        raise ValueError(f"keyframe database of {source} has dim {db.dim}, model.dim is {cfg.model.dim}")
    return LoadedState(learner, db, int(extra.get("next_keyframe_id", 0)), learner_diffs)
