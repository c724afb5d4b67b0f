"""Demo scoring against hand-worked ground truth (the full demo is `make demo`, not a unit test)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_ros.demo import Match, evaluate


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


def test_evaluate_hand_worked():
    matches = [m(2, 0, 0.95), m(3, 1, 0.9), m(4, 1, 0.8), m(7, 0, 0.99), m(6, 5, 0.7)]
    res = evaluate(KFS, matches, threshold=0.85, gt_dist=1.0, gt_yaw_deg=30, exclude_s=10, exclude_n=1)
    a, b = res["A"], res["B"]
    assert (a["keyframes"], a["revisits"], a["predicted"], a["tp"]) == (5, 2, 2, 1)
    assert a["precision"] == 0.5 and a["recall"] == 0.5
    assert a["r_at_100p"] == 0.5  # 0.95 right, then 0.9 wrong
    assert (b["keyframes"], b["revisits"], b["predicted"], b["tp"]) == (3, 1, 1, 0)
    assert b["precision"] == 0.0 and b["recall"] == 0.0 and b["r_at_100p"] == 0.0  # cross-env match is wrong
    low = evaluate(KFS, matches, threshold=0.75, gt_dist=1.0, gt_yaw_deg=30, exclude_s=10, exclude_n=1)
    assert low["A"]["tp"] == 2 and low["A"]["recall"] == 1.0 and low["A"]["precision"] == pytest.approx(2 / 3)


def test_evaluate_without_revisits_or_matches():
    res = evaluate(KFS[:2], [], threshold=0.5, gt_dist=1.0, gt_yaw_deg=30, exclude_s=10, exclude_n=0)
    assert res["A"]["revisits"] == 0 and math.isnan(res["A"]["recall"]) and math.isnan(res["A"]["precision"])
