"""bench.bench_demo_sync's gate probe: the learning node's descriptors gated at the threshold
matched by share to the frozen node's gate, on a hand-made trajectory."""

import math

import numpy as np
import pytest

from bench.bench_demo_sync import FROZEN, LEARNING, gate_probe


def pose(x, yaw_deg=0.0):
    h = math.radians(yaw_deg) / 2
    return np.array([x, 0.0, 0.0, 0.0, 0.0, math.sin(h), math.cos(h)])


def trajectory():
    """A 30 m line driven twice, one keyframe per metre and second: the second pass revisits the first."""
    xs = list(range(30)) + list(range(30))
    return [(int(t * 1e9), "A", pose(x)) for t, x in enumerate(xs)]


def node(kfs, desc):
    return {"_keyframes": kfs, "_descriptors": desc}


def descriptors(kfs, rng):
    """Similar where the poses are: a unit vector per metre along the line, plus noise."""
    base = rng.normal(size=(30, 16))
    d = np.stack([base[int(p[0])] for _, _, p in kfs]) + 0.3 * rng.normal(size=(len(kfs), 16))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_a_lower_scale_loses_revisits_at_the_fixed_gate_and_keeps_them_at_the_matched_one():
    kfs, rng = trajectory(), np.random.default_rng(0)
    plain = descriptors(kfs, rng)
    frozen = np.hstack([plain, np.ones((len(kfs), 1))])  # cosines (cos + 1) / 2: a higher scale
    params = {"verification.top_k": 3, "retrieval.min_similarity": 0.8}
    g = gate_probe({"seed": 1, "nodes": {LEARNING: node(kfs, plain), FROZEN: node(kfs, frozen)}}, params)
    ret = g["retrievable"]
    # the same ranking on both scales: the matched gate hands verification the same revisits and work
    assert ret["learning_matched"] == pytest.approx(ret["frozen"]) and ret["frozen"] > 0.5
    assert g["load"]["matched"] == pytest.approx(g["load"]["reference"])
    # 0.8 on the lower scale is (0.8 + 1) / 2 = 0.9 on the higher one: fewer pass
    assert ret["learning_fixed"] < ret["frozen"]
    assert g["threshold"] < 0.8


def test_nodes_with_different_keyframes_are_refused():
    kfs, rng = trajectory(), np.random.default_rng(0)
    d = descriptors(kfs, rng)
    out = {"seed": 7, "nodes": {LEARNING: node(kfs, d), FROZEN: node(kfs[:-1], d[:-1])}}
    with pytest.raises(RuntimeError, match="seed 7: the two nodes made different keyframes"):
        gate_probe(out, {"verification.top_k": 3, "retrieval.min_similarity": 0.8})
