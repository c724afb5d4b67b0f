"""The demo's plot (the full demo is `make demo`, not a test)."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_ros.replay.bag_replay import NODES
from airloop_ros.replay.demo import write_plot
from airloop_ros.replay.scoring import trajectory_ate


def test_write_plot_writes_a_png(tmp_path):
    st = 100.0 + 0.1 * np.arange(30)   # a straight drive and an odometry drifting sideways
    gt = np.array([[0.5 * k, 0, 0, 0, 0, 0, 1.0] for k in range(30)])
    odo = np.array([[0.5 * k, 0.02 * k * k, 0, 0, 0, 0, 1.0] for k in range(30)])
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
