"""The pose graph under random and adversarial input streams: nothing but counted refusals, a finite map,
and an honest stream interleaved with hostile messages ends where the honest stream alone ends."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.posegraph import REASONS, PoseGraph, Rejected


def _route(n):
    """A square-ish drive: keyframes 1 m apart, a turn every 10, odometry with a little drift."""
    rng = np.random.default_rng(0)
    poses, yaw, xy = [], 0.0, np.zeros(2)
    for i in range(n):
        if i and i % 10 == 0:
            yaw += np.pi / 2
        xy = xy + [np.cos(yaw), np.sin(yaw)] + rng.normal(0, 0.01, 2)
        poses.append(np.array([xy[0], xy[1], 0, 0, 0, np.sin(yaw / 2), np.cos(yaw / 2)]))
    return poses


def _rel(a, b):
    """T_a^-1 T_b for planar poses."""
    ya, yb = 2 * np.arctan2(a[5], a[6]), 2 * np.arctan2(b[5], b[6])
    d = b[:2] - a[:2]
    c, s = np.cos(-ya), np.sin(-ya)
    dy = yb - ya
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], 0, 0, 0, np.sin(dy / 2), np.cos(dy / 2)])


def _honest(n=60):
    """(kind, args) of an honest stream: keyframes, and loops back to the first lap's keyframes."""
    poses = _route(n)
    out = []
    for i, p in enumerate(poses):
        out.append(("kf", (i, 100.0 + i * 0.5, p)))
        if i >= 40 and i % 5 == 0:
            out.append(("loop", (i, i - 40, _rel(poses[i - 40], p), np.eye(6) * 1e-3)))
    return out


def _hostile(rng, newest_id, newest_t):
    """One adversarial or random message."""
    k = int(rng.integers(12))
    big = float(rng.choice([1e300, 1e30, -1e30, np.inf, np.nan]))
    q = rng.normal(size=4)
    if k == 0:
        return "kf", (int(rng.integers(2**62, 2**63)), newest_t + 1.0, np.r_[0, 0, 0, 0, 0, 0, 1.0])
    if k == 1:
        return "kf", (newest_id + 1, float(2**31 - 1), np.r_[0, 0, 0, 0, 0, 0, 1.0])
    if k == 2:
        return "kf", (newest_id + 1, newest_t + 0.1, np.r_[big, 0, 0, 0, 0, 0, 1.0])
    if k == 3:
        return "kf", (newest_id + 1, newest_t + 0.1, np.r_[0, 0, 0, q * rng.choice([100.0, 1e-6])])
    if k == 4:
        return "kf", (int(rng.integers(0, max(newest_id, 1))), newest_t - 5.0, np.r_[0, 0, 0, 0, 0, 0, 1.0])
    if k == 5:
        return "kf", (newest_id + 1, big, np.r_[0, 0, 0, 0, 0, 0, 1.0])
    ids = (int(rng.integers(0, newest_id + 1)), int(rng.integers(0, newest_id + 1)))
    if k == 6:
        return "loop", (*ids, np.r_[big, 0, 0, 0, 0, 0, 1.0], np.eye(6) * 1e-3)
    if k == 7:
        return "loop", (*ids, np.r_[0, 0, 0, q * 100.0], np.eye(6) * 1e-3)
    if k == 8:
        return "loop", (*ids, np.r_[1, 0, 0, 0, 0, 0, 1.0], rng.choice([-1.0, 0.0, np.nan, 1e300]) * np.eye(6))
    if k == 9:
        return "loop", (newest_id, newest_id, np.r_[0, 0, 0, 0, 0, 0, 1.0], np.eye(6) * 1e-3)
    if k == 10:   # a confident wrong loop: tens of metres off
        return "loop", (*ids, np.r_[rng.uniform(-50, 50), rng.uniform(-50, 50), 0, 0, 0, 0, 1.0], np.eye(6) * 1e-4)
    return "loop", (int(rng.integers(2**40, 2**63)), ids[0], np.r_[0, 0, 0, 0, 0, 0, 1.0], np.eye(6) * 1e-3)


def _apply(g, kind, args, hostile=False):
    try:
        if kind == "kf":
            g.add_keyframe(*args)
        else:
            g.add_loop(*args)
        return None
    except Rejected as e:
        assert e.reason in REASONS
        return e.reason


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_hostile_stream_leaves_the_honest_map_and_only_counted_refusals(seed):
    rng = np.random.default_rng(seed)
    clean = PoseGraph()
    for kind, args in _honest():
        assert _apply(clean, kind, args) is None
    g = PoseGraph()
    refused = hostile = 0
    newest_id, newest_t = 0, 100.0
    for kind, args in _honest():
        if kind == "kf":
            newest_id, newest_t = args[0], args[1]
        _apply(g, kind, args)   # an honest message can be held or refused (e.g. after a hostile far keyframe)
        for _ in range(int(rng.integers(0, 3))):
            hk, ha = _hostile(rng, newest_id, newest_t)
            hostile += 1
            refused += _apply(g, hk, ha) is not None
    assert hostile >= 40 and refused >= 0.5 * hostile
    ids, _, poses = g.trajectory()
    assert np.all(np.isfinite(poses))
    # every honest keyframe is in the graph, nothing else is; the map is the honest one
    assert ids.tolist() == clean.trajectory()[0].tolist()
    diff = np.abs(poses[:, :3] - clean.trajectory()[2][:, :3]).max()
    assert diff < 0.05, diff
    # every honest loop is in; a hostile one that got in (a covariance so large it carries nothing) moved
    # nothing (above)
    assert g.n_loops >= clean.n_loops


def test_random_garbage_never_raises_anything_but_rejected():
    rng = np.random.default_rng(7)
    g = PoseGraph()
    for i in range(400):
        kind = "kf" if rng.random() < 0.5 else "loop"
        vals = rng.choice([0.0, 1.0, -1.0, 1e300, np.nan, np.inf, 1e-300], size=7) * rng.normal(size=7)
        if kind == "kf":
            args = (int(rng.integers(0, 2**63)), float(rng.choice([rng.uniform(0, 1e9), np.nan, -1.0])), vals,
                    None if rng.random() < 0.5 else rng.normal(size=36))
        else:
            args = (int(rng.integers(0, 50)), int(rng.integers(0, 50)), vals, rng.normal(size=36))
        _apply(g, kind, args)
    assert np.all(np.isfinite(g.trajectory()[2]))
    assert set(g.counts) <= set(REASONS)
