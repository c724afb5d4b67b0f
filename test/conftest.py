"""Shared test set-up.

- A ROS domain of its own for each test run: a random ``ROS_DOMAIN_ID`` held
  with a lock file for the whole run, so two runs on one machine never share a
  DDS domain (every rclpy process the tests start inherits it).
- ``shared_data``: the real data sets in ../shared/data (skips when absent).
- ``condition_pairs``: frame pairs of one synthetic place under two conditions
  (the verification tests' cross-condition revisits).
"""

from __future__ import annotations

import atexit
import fcntl
import os
import random
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# ../shared/data beside the checkout; AIRLOOP_SHARED_DATA points elsewhere.
SHARED_DATA = Path(os.environ.get("AIRLOOP_SHARED_DATA", REPO.parent / "shared" / "data"))

# Fast DDS maps domain d to UDP ports 7400 + 250 d (+ offsets): ids up to 232 are valid.
_DOMAIN_IDS = list(range(1, 200))
_domain_lock = None


def _claim_domain_id() -> int:
    global _domain_lock
    rng = random.SystemRandom()
    ids = _DOMAIN_IDS[:]
    rng.shuffle(ids)
    for domain in ids:
        fh = open(os.path.join(tempfile.gettempdir(), f"airloop_test_domain_{domain}.lock"), "w")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _domain_lock = fh  # held (open) until this pytest process exits
        atexit.register(fh.close)
        return domain
    raise RuntimeError("no free ROS_DOMAIN_ID in 1..199 (all locked by other test runs)")


ROS_DOMAIN_ID = _claim_domain_id()
os.environ["ROS_DOMAIN_ID"] = str(ROS_DOMAIN_ID)


@pytest.fixture(scope="session")
def ros_domain_id() -> int:
    return ROS_DOMAIN_ID


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; skips the test when the folder is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not available: {SHARED_DATA} is absent (CI has it)")
    return SHARED_DATA


def _condition_pairs(seed: int, map_env: str, query_env: str, frames: int, map_step: int = 2,
                     query_step: int = 6, max_dist_m: float = 1.5, max_yaw_deg: float = 20.0,
                     far_m: float = 8.0):
    """(map, query, revisits, far): the two :class:`~bags_tools.synth.world.SynthEnvironment` s of one
    layout (its geometry is the same under every condition), ``(map frame, query frame)`` pairs where
    the query (every ``query_step``-th frame from 1) is within ``max_dist_m`` / ``max_yaw_deg`` of its
    nearest map keyframe (every ``map_step``-th frame), and for the queries with ``q % 4 == 1`` a map
    keyframe at least ``far_m`` away (drawn by the frame number: reproducible)."""
    import numpy as np

    from airloop_core.groundtruth import pose_differences
    from bags_tools.synth.world import SynthEnvironment

    world_map = SynthEnvironment(seed, map_env, frames)
    world_query = SynthEnvironment(seed, query_env, frames)
    keys = np.arange(0, frames, map_step)
    revisits, far = [], []
    for q in range(1, frames, query_step):
        d, dyaw = pose_differences(world_map.poses[keys], world_query.poses[q])
        m = int(np.argmin(d + 0.05 * dyaw))
        if d[m] <= max_dist_m and dyaw[m] <= max_yaw_deg:
            revisits.append((int(keys[m]), q))
        if q % 4 == 1:
            other = keys[d >= far_m]
            if len(other):
                far.append((int(other[(7 * q) % len(other)]), q))
    return world_map, world_query, revisits, far


@pytest.fixture(scope="session")
def condition_pairs():
    """``condition_pairs(seed, map_env, query_env, frames, ...)`` -> (map world, query world, revisits,
    far) (:func:`_condition_pairs`)."""
    return _condition_pairs


class _Spawner:
    """Starts child processes in their own process group and always reaps them."""

    def __init__(self) -> None:
        self.procs: list = []

    def __call__(self, args, **kwargs):
        import subprocess

        kwargs.setdefault("stdout", subprocess.PIPE)
        kwargs.setdefault("stderr", subprocess.PIPE)
        kwargs.setdefault("text", True)
        proc = subprocess.Popen(args, start_new_session=True, **kwargs)
        self.procs.append(proc)
        return proc

    def cleanup(self) -> None:
        import signal
        import subprocess

        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                    proc.wait(timeout=5)
                except (subprocess.TimeoutExpired, ProcessLookupError):
                    try:
                        os.killpg(proc.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    proc.wait(timeout=5)
            for stream in (proc.stdout, proc.stderr):
                if stream is not None:
                    stream.close()


@pytest.fixture
def spawn():
    """``spawn([cmd...])`` -> Popen; every process is SIGINT/SIGKILLed at teardown."""
    spawner = _Spawner()
    try:
        yield spawner
    finally:
        spawner.cleanup()
