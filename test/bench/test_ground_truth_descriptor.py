"""bench.bench_demo_sync's oracle descriptor: similarity falls with pose distance, the ground-truth
boundary sits at the gate, and the nearest pose ranks first."""

import numpy as np
import pytest

from bench.bench_demo_sync import GroundTruthDescriptor


def pose(x, y, yaw_deg):
    h = np.radians(yaw_deg) / 2
    return np.array([x, y, 0.0, 0.0, 0.0, np.sin(h), np.cos(h)])


@pytest.fixture(scope="module")
def g():
    return GroundTruthDescriptor(1024, seed=3)


def test_unit_norm_and_deterministic(g):
    d = g(pose(1.0, 2.0, 40.0))
    assert d.dtype == np.float32 and abs(np.linalg.norm(d) - 1) < 1e-5
    assert np.array_equal(d, GroundTruthDescriptor(1024, seed=3)(pose(1.0, 2.0, 40.0)))


def test_similarity_falls_with_distance_and_yaw(g):
    a = g(pose(5.0, -3.0, 10.0))
    by_dist = [float(a @ g(pose(5.0 + dx, -3.0, 10.0))) for dx in (0.0, 1.0, 2.0, 3.0, 5.0, 10.0)]
    by_yaw = [float(a @ g(pose(5.0, -3.0, 10.0 + dy))) for dy in (0.0, 15.0, 30.0, 60.0, 170.0)]
    assert by_dist == sorted(by_dist, reverse=True) and by_yaw == sorted(by_yaw, reverse=True)
    assert by_dist[-1] < 0.3 and by_yaw[-1] < 0.3


def test_boundary_sits_at_the_gate(g):
    a = g(pose(0.0, 0.0, 0.0))
    # 3 m or 30 deg away: near 0.8 (random features: a few hundredths of noise at 1024 dims)
    assert abs(float(a @ g(pose(3.0, 0.0, 0.0))) - 0.8) < 0.05
    assert abs(float(a @ g(pose(0.0, 0.0, 30.0))) - 0.8) < 0.05
    assert float(a @ g(pose(1.0, 0.5, 10.0))) > 0.8 > float(a @ g(pose(6.0, 0.0, 0.0)))


def test_nearest_pose_ranks_first(g):
    rng = np.random.default_rng(0)
    db = [pose(*rng.uniform(-30, 30, 2), rng.uniform(-180, 180)) for _ in range(300)]
    d = np.stack([g(p) for p in db])
    hits = 0
    for _ in range(50):
        j = int(rng.integers(len(db)))
        q = db[j] + np.r_[rng.normal(0, 0.2, 2), np.zeros(5)]
        hits += int(np.argmax(d @ g(q)) == j)
    assert hits >= 45
