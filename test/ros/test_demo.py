"""The demo's plot (the full demo is `make demo`, not a test)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_ros.demo import write_plot
from airloop_ros.replay import NODES, Match
from airloop_ros.scoring import (trajectory_ate)


def kf(t_s, env, x, y, yaw_deg):
    h = math.radians(yaw_deg) / 2
    return (int(t_s * 1e9), env, np.array([x, y, 0, 0, 0, math.sin(h), math.cos(h)]))


KFS = [
    kf(0, "A", 0, 0, 0), kf(20, "A", 10, 0, 0), kf(40, "A", 0.5, 0, 0),    # k2 revisits k0
    kf(60, "A", 10, 0.5, 180), kf(80, "A", 10.2, 0, 0),                    # k3 turned around; k4 revisits k1
    kf(100, "B", 0, 0, 0), kf(120, "B", 0, 0, 0), kf(140, "B", 0, 0, 0),   # k6: k5 is its excluded neighbour
]


def m(q, r, sim):
    return Match(KFS[q][0], KFS[r][0], sim)


def unit(deg):
    return [math.cos(math.radians(deg)), math.sin(math.radians(deg))]


def yaw_pose(x, y, yaw_deg):
    h = math.radians(yaw_deg) / 2
    return np.array([x, y, 0, 0, 0, math.sin(h), math.cos(h)])


def _drifting_square(n=40, drift_deg_per_step=0.6):
    """Ground truth around a 10 m square and an odometry whose heading drifts; stamps 10 Hz."""
    side = n // 4
    gt, odo = [], []
    x = y = ox = oy = 0.0
    oyaw = 0.0
    for k in range(n):
        yaw = 90.0 * (k // side)
        gt.append(yaw_pose(x, y, yaw))
        odo.append(yaw_pose(ox, oy, oyaw))
        step = 10.0 / side
        x, y = x + step * math.cos(math.radians(yaw)), y + step * math.sin(math.radians(yaw))
        oyaw = yaw + drift_deg_per_step * (k + 1)
        ox, oy = ox + step * math.cos(math.radians(oyaw)), oy + step * math.sin(math.radians(oyaw))
    st = 100.0 + 0.1 * np.arange(n)
    return st, np.array(gt), np.array(odo)


def test_write_plot_writes_a_png(tmp_path):
    st, gt, odo = _drifting_square()
    g_env = ["A"] * len(st)
    res = trajectory_ate(st, gt, odo, st, g_env, gt)
    out = write_plot(tmp_path / "plots" / "t.png", {NODES[0]: res, NODES[1]: {}})
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    import matplotlib.image
    img = matplotlib.image.imread(out)
    assert img.shape[0] > 500 and img.shape[1] > 300  # two rows (nodes), one column
    with pytest.raises(ValueError, match="nothing to plot"):
        write_plot(tmp_path / "e.png", {})
