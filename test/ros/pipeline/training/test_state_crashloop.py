"""Crash loop: a child process saves the node state over and over and is killed (SIGKILL) at random moments.

After every kill the state file must load and hold a state at least as new as
the last save the child reported (never a half-written or mixed learner and
database), and the next successful save must leave no temporaries behind.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time

import numpy as np

from airloop_ros.settings import validate
from airloop_ros.pipeline.training.state_file import read_state
from airloop_ros.testing import TINY, wait_for
from airloop_ros.testing.state_saver import save_forever

ROUNDS = 12


def _temporaries(folder) -> set[str]:
    return {n for n in os.listdir(folder) if n.startswith(".state.ckpt.") and n.endswith(".tmp")}


def test_kill_9_at_random_points_of_saving_never_loses_the_state(tmp_path):
    rng = np.random.default_rng(7)
    p = validate(TINY | {"state.directory": str(tmp_path), "state_path": "state.ckpt"})
    # forkserver: each child is forked from a fresh single-threaded server, not from this process,
    # whose torch / OpenMP thread pools (made by the loads below, or by earlier tests) a fork would
    # copy mid-use and the child deadlock in
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["airloop_ros.testing.state_saver"])   # imported once, by the server
    confirmed, leftovers_seen, killed_mid_write = 0, set(), 0
    for round_ in range(ROUNDS + 1):  # the last round only checks the sweep of the previous kill's leftovers
        # lock=False: a child SIGKILLed while holding a synchronised Value's lock would block every
        # later read of it here forever (a raw int64 is read and written whole)
        saved = ctx.Value("q", 0, lock=False)
        proc = ctx.Process(target=save_forever, args=(str(tmp_path), saved), daemon=True)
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
