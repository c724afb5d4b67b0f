"""Crash loop: a child process saves the node state over and over and is killed (SIGKILL) at random moments.

After every kill the state file must load and hold a state at least as new as
the last save the child reported (never a half-written or mixed learner and
database), and the next successful save must leave no temporaries behind.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time

import numpy as np

from airloop_ros.database import KeyframeDatabase
from airloop_ros.keyframes import KeyframeSelector
from airloop_ros.params import validate
from airloop_ros.queues import DropOldestQueue
from airloop_ros.retrieval import RetrievalState
from airloop_ros.stats import Stats
from airloop_ros.testing import TINY, wait_for
from airloop_ros.trainer import Trainer

from airloop_ros.learner_setup import learner_from_params, make_snapshot

from airloop_ros.node_state import read_state

ROUNDS = 12


def _child(folder: str, saved) -> None:
    """Forked (the imports are inherited): load the state if any, then add keyframes and save, forever."""
    p = validate(TINY | {"state.directory": folder, "state_path": "state.ckpt"})
    learner = learner_from_params(p)
    retrieval = RetrievalState(KeyframeDatabase(p["model.dim"], True, 90, keep_thumbnails=True),
                               make_snapshot(learner), True)
    selector = KeyframeSelector(0.5, 15.0, 0.0)
    t = Trainer(p, learner, DropOldestQueue(4), retrieval, selector, Stats(), logging.getLogger("child"),
                lambda env: None, lambda: None, lambda reason, detail: None, threading.Event())
    if os.path.exists(os.path.join(folder, "state.ckpt")):
        t.install("state.ckpt")
    rng = np.random.default_rng(len(retrieval.db))
    while True:
        n = selector.next_id
        desc = rng.normal(size=p["model.dim"]).astype(np.float32)
        # thumbnails of noise: large enough that a write takes a while
        for k in range(n, n + 8):
            retrieval.db.add(k, (k + 1) * 10**9, "env", None, "cam", desc, 0,
                             rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
        selector.next_id = n + 8
        t.save("state.ckpt", include_memory=False)
        saved.value = n + 8


def _temporaries(folder) -> set[str]:
    return {n for n in os.listdir(folder) if n.startswith(".state.ckpt.") and n.endswith(".tmp")}


def test_kill_9_at_random_points_of_saving_never_loses_the_state(tmp_path):
    rng = np.random.default_rng(7)
    p = validate(TINY | {"state.directory": str(tmp_path), "state_path": "state.ckpt"})
    ctx = multiprocessing.get_context("fork")
    confirmed, leftovers_seen, killed_mid_write = 0, set(), 0
    for round_ in range(ROUNDS + 1):  # the last round only checks the sweep of the previous kill's leftovers
        saved = ctx.Value("q", 0)
        proc = ctx.Process(target=_child, args=(str(tmp_path), saved), daemon=True)
        proc.start()
        try:
            wait_for(lambda: saved.value > 0 or not proc.is_alive(), 60, f"round {round_}: a first save")
            assert proc.is_alive(), f"child died: exit code {proc.exitcode}"
            # the first save of this run has swept the temporaries the previous kill left
            assert not (leftovers_seen & _temporaries(tmp_path)), "stale temporaries survived a save"
            if round_ == ROUNDS:
                break
            if round_ % 2:
                time.sleep(float(rng.uniform(0.0, 0.3)))  # anywhere in the loop of saves
            else:  # inside a write: as soon as a temporary exists, after a random short delay
                deadline = time.monotonic() + 10
                while not _temporaries(tmp_path) and time.monotonic() < deadline:
                    pass
                time.sleep(float(rng.uniform(0.0, 0.002)))
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.join(30)
        confirmed = max(confirmed, saved.value)
        left = _temporaries(tmp_path)
        killed_mid_write += bool(left)
        leftovers_seen = left
        state = read_state(str(tmp_path / "state.ckpt"), p)  # a valid state, always
        n = len(state.db)
        # the last reported save, or the one after it (written, killed before it was reported)
        assert n in (confirmed, confirmed + 8), (n, confirmed)
        assert state.db.ids() == list(range(n)) and state.next_keyframe_id == n
        confirmed = n
    assert confirmed >= 8 * ROUNDS
    assert killed_mid_write >= 1, "no kill landed inside a write: the test did not test the crash"
