"""bench/frozen_latency.py: what it reads of the replay's processes."""

from __future__ import annotations

import subprocess
import sys

from bench.frozen_latency import ProcessCpu


def test_process_cpu_counts_the_children_of_a_role_and_ignores_the_others():
    cpu = ProcessCpu(roles={"busy": ("timeit",), "other": ("airloop_no_such_module",)})
    try:
        busy = subprocess.run([sys.executable, "-m", "timeit", "-n", "20000000", "pass"], capture_output=True)
        idle = subprocess.run([sys.executable, "-c", "import time; time.sleep(1.2)"], capture_output=True)
    finally:
        cpu.stop()
    assert busy.returncode == 0 and idle.returncode == 0
    s = cpu.seconds()
    assert s["busy"] is not None and s["busy"] > 0.2     # the busy child, sampled while it ran
    assert s["other"] is None                           # no child ran that module; the sleeper has none
