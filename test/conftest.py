"""Shared test set-up.

- A ROS domain of its own for each test run: a random ``ROS_DOMAIN_ID`` held
  with a lock file for the whole run, so two runs on one machine never share a
  DDS domain (every rclpy process the tests start inherits it).
- ``shared_data``: the real data sets in ../shared/data (skips when absent).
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
