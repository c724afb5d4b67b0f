"""bench.process_memory: this process's resident memory, and a process that is gone."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from bench.process_memory import rss_mib


def test_rss_grows_with_a_touched_allocation_and_the_peak_stays_above_it():
    rss0, hwm0 = rss_mib()
    block = np.ones(64 * 2**20 // 8)   # 64 MiB, touched
    rss1, hwm1 = rss_mib()
    assert rss1 - rss0 > 48 and hwm1 >= rss1 and hwm1 >= hwm0
    del block
    assert rss_mib(os.getpid())[1] >= hwm1 - 1.0   # by pid: the same process


def test_a_process_that_is_gone_raises():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    with pytest.raises(OSError):
        rss_mib(p.pid)
