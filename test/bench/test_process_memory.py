"""bench.process_memory: this process's resident memory, and a process that is gone."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bench.process_memory import rss_mib


# Measured in a fresh interpreter: in the suite's process, memory freed by earlier tests can stay
# resident in the allocator and serve this allocation without a new page (one run saw RSS unchanged).
GROWTH = """
import os, numpy as np
from bench.process_memory import rss_mib
rss0, hwm0 = rss_mib()
block = np.ones(64 * 2**20 // 8)   # 64 MiB, touched
rss1, hwm1 = rss_mib()
del block
print(rss0, hwm0, rss1, hwm1, rss_mib(os.getpid())[1])
"""


def test_rss_grows_with_a_touched_allocation_and_the_peak_stays_above_it():
    out = subprocess.run([sys.executable, "-c", GROWTH], capture_output=True, text=True, timeout=60, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    rss0, hwm0, rss1, hwm1, hwm_by_pid = (float(v) for v in out.stdout.split())
    assert rss1 - rss0 > 48 and hwm1 >= rss1 and hwm1 >= hwm0
    assert hwm_by_pid >= hwm1 - 1.0   # by pid: the same process, and the peak stays


def test_a_process_that_is_gone_raises():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    with pytest.raises(OSError):
        rss_mib(p.pid)
