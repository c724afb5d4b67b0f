"""airloop_core must import (and work) without rclpy or any ROS message package."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import importlib, pkgutil, sys
import airloop_core
names = [m.name for m in pkgutil.walk_packages(airloop_core.__path__, 'airloop_core.')]
for name in names:
    importlib.import_module(name)
ros = sorted(m for m in sys.modules if m.split('.')[0] in
             ('rclpy', 'airloop_msgs', 'sensor_msgs', 'std_msgs', 'nav_msgs', 'geometry_msgs'))
print(len(names), ros)
"""


def test_every_core_module_imports_without_ros():
    proc = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    count, ros = proc.stdout.split(" ", 1)
    assert int(count) >= 20  # model, memory, losses, metrics, learner, ... all walked
    assert ros.strip() == "[]"
