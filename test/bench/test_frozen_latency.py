"""bench/frozen_latency.py: what it reads of the replay's processes."""

from __future__ import annotations

import subprocess
import sys

from airloop_ros.testing import wait_for
from bench.frozen_latency import ProcessCpu


def test_process_cpu_counts_the_children_of_a_role_and_ignores_the_others():
    cpu = ProcessCpu(roles={"busy": ("timeit",), "other": ("airloop_no_such_module",)})
    busy = subprocess.Popen([sys.executable, "-m", "timeit", "-n", "2000000000", "pass"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)   # spins until killed
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        wait_for(lambda: (cpu.seconds()["busy"] or 0.0) > 0.2, 60, "the busy child's CPU, sampled while it runs")
    finally:
        for p in (busy, idle):
            p.kill()
            p.wait()
        cpu.stop()
    assert cpu.seconds()["other"] is None   # no child ran that module; the sleeper runs none
