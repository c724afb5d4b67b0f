"""The trainer's side of the node state: the learner's state, save (the store first, the state file
last), install / load of a state file, and autosave.

A mixin of :class:`airloop_ros.pipeline.training.trainer.Trainer` (it runs on the trainer thread, as the rest): it uses
the trainer's ``config`` / ``state_cfg``, ``learner``, ``remote`` (process mode), ``retrieval``,
``selector``, ``stats``, ``log`` and its save bookkeeping (``_saved_marker``, ``_last_save_mono``).
Where states may live and what a file holds is :mod:`airloop_ros.pipeline.training.state_file`'s.
"""

from __future__ import annotations

import os
import time

import numpy as np

from airloop_core.checkpoint import state_from_bytes
from airloop_ros.pipeline.records import Snapshot
from airloop_ros.storage.keyframe_store import remove_unreferenced
from airloop_ros.pipeline.training.state_file import (
    check_overwritable,
    read_state,
    resolve_state_path,
    state_directory,
    write_state,
)
from airloop_ros.pipeline.training.allocator import trim
from airloop_ros.pipeline.training.learner_setup import make_snapshot

__all__ = ["StateKeeping"]


class StateKeeping:
    """Save, load and autosave of :class:`~airloop_ros.pipeline.training.trainer.Trainer` (see module docstring)."""

    def unsaved(self) -> bool:
        """Anything new (model version, database size) since the last save or load."""
        return (self.version, len(self.retrieval.db)) != self._saved_marker

    def learner_state(self, include_memory: bool) -> dict:
        """The learner's state now (process mode: asked of the child, in order with what was sent)."""
        if self.remote is None:
            return self.learner.state_dict(include_memory=include_memory)
        if self.learner_down:
            # a save does not wait out the back-off: restart now (the log replayed), then ask
            self._restart_at = 0.0
            self._poll_remote()
            if self.learner_down:
                raise RuntimeError(f"learner process down ({self.learner_down}): its state cannot be saved now")
        with self.remote.request("state", include_memory, timeout=120.0) as payload:   # a spooled file
            return state_from_bytes(payload, "learner process state")

    def save(self, path: str, include_memory: bool) -> dict:
        """Learner + keyframe database to one state file (inside the state directory); all or nothing."""
        target = resolve_state_path(self.state_cfg, path)
        folder = os.path.dirname(target)
        if folder == state_directory(self.state_cfg):
            os.makedirs(folder, mode=0o700, exist_ok=True)  # the state directory itself may be new
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"folder for state file {path} does not exist: {folder}")
        check_overwritable(target)
        learner_state = self.learner_state(include_memory)
        version = int(learner_state["version"])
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
        path = resolve_state_path(self.state_cfg, path)
        with r.lock:  # the worker must not see a half-swapped learner/database pair
            state = read_state(path, self.config)
            self.learner = state.learner
            db = r.db
            if state.db is not None:
                db = state.db
                self.selector.load_state_dict({"next_id": state.next_keyframe_id})
            env = self.learner.env_name if self.learner.env_active else None
            if env:
                self.set_environment(env)
            snap = make_snapshot(self.learner)
            self.latest = snap
            old = r.db
            r.install(db, snap)
            if old is not db and old.has_store() and (not db.has_store() or old.store is not db.store):
                old.close_store()  # no part reads the replaced database any more (all go through r.db)
        if self.remote is not None:
            self._spawn()   # the loaded learner replaces the running one (nothing replayed)
        if state.db is not None and state.db.has_store() and state.db.store.path is not None:
            remove_unreferenced(path, state.db.store.id)
        if state.adopted:
            for name, (_, theirs) in state.adopted.items():
                self.config.set(name, theirs)  # on the sections the status and diagnostics read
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
        return {"model_version": snap.version, "path": resolve_state_path(self.state_cfg, path)}

    def _autosave(self) -> None:
        period = self.state_cfg.autosave_period_s
        path = self.state_cfg.path
        if not path or period <= 0 or time.monotonic() - self._last_save_mono < period:
            return
        self._last_save_mono = time.monotonic()
        if not self.unsaved():
            return  # nothing new since the last save
        try:
            self.save(path, self.state_cfg.autosave_include_memory)
            self.log.info(f"autosaved state to {path} (model version {self._saved_marker[0]})")
            trim()  # a save's temporaries are freed now: hand their pages back
        except Exception as exc:
            self.drop("autosave_error", f"{type(exc).__name__}: {exc}")
