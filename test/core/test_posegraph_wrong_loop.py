"""One confident wrong loop on a drifted route (what bench_slam's seed 32 met end to end).

The route turns sharply between keyframes 0.2 s apart; with a turn-rate limit of 6 rad/s (the
backend's default then) the graph splits into segments (odometry jumps) that only loops tie, as
real odometry resets split it; the keyframes carry no covariance (the noise model is
used), as the node sent them. A wrong loop (a keyframe really >= 10 m away, a small claimed
offset, a verified candidate's covariance) is the first to join its two segments: no
marginal can refuse it, and alone it moves a whole segment by metres.
"""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.metrics.ate import ate
from airloop_core.posegraph import PoseGraph, Rejected
from bags_tools.synth import world
from bags_tools.synth.loops import true_loops, wrong_loops


@pytest.fixture(scope="module")
def route():
    gt_all, track = world.route_odometry(32, "meadow_summer", 500)
    idx = np.arange(0, 500, 2)
    loops = true_loops(gt_all[idx], np.random.default_rng(0), sigma_m=0.03, sigma_deg=0.5)
    return gt_all[idx], track.poses[idx], 1000.0 + idx * 0.1, loops


SEGMENTED = {"max_turn_rate_rps": 6.0}


def _run(route, loops, **options):
    gt, odom, stamps, _ = route
    g = PoseGraph(**{**SEGMENTED, **options})
    by_query: dict[int, list] = {}
    for e in loops:
        by_query.setdefault(e.query, []).append(e)
    refused = {}
    for i in range(len(gt)):
        g.add_keyframe(i, stamps[i], odom[i])
        for e in by_query.get(i, []):
            try:
                g.add_loop(e.query, e.match, e.relative_pose_match_query, e.covariance)
            except Rejected as r:
                refused[(e.query, e.match)] = r.reason
    return g, ate(g.trajectory()[2], gt).rmse, refused


@pytest.mark.parametrize("rng_seed", [0, 1])
def test_a_lone_confident_wrong_loop_is_held_and_expires_instead_of_bending_the_map(route, rng_seed):
    gt, _, _, loops = route
    wrong = wrong_loops(gt, 1, np.random.default_rng(rng_seed), sigma_m=0.03, sigma_deg=0.5)
    mixed = sorted(loops + wrong, key=lambda e: e.query)
    assert len(loops) >= 20 and not wrong[0].correct
    assert np.linalg.norm(gt[wrong[0].query, :3] - gt[wrong[0].match, :3]) >= 10.0
    clean, clean_ate, clean_refused = _run(route, loops)
    assert clean.n_segments > 1 and clean.n_loops == len(loops) and not clean_refused
    # The loop is dangerous: the robust kernel alone lets it wreck the map.
    _, kernel_ate, _ = _run(route, mixed, consistency_gate=None)
    assert kernel_ate > 3 * clean_ate
    g, got_ate, refused = _run(route, mixed)
    assert got_ate <= 1.05 * clean_ate
    assert g.n_loops == len(loops) and g.n_held == 0 and not refused
    # counted: held once more than the clean run (no loop vouched for it), then expired
    assert g.counts["loop_held"] == clean.counts["loop_held"] + 1
    assert g.counts["loop_held_expired"] == clean.counts["loop_held_expired"] + 1
    pairs = {(min(a, b), max(a, b)) for k, a, b, _, _ in g.edges() if k == "loop"}
    assert (min(wrong[0].query, wrong[0].match), max(wrong[0].query, wrong[0].match)) not in pairs


def test_with_the_default_turn_rate_the_route_stays_one_segment_and_the_wrong_loop_does_no_harm(route):
    gt, odom, stamps, loops = route
    wrong = wrong_loops(gt, 1, np.random.default_rng(0), sigma_m=0.03, sigma_deg=0.5)
    results = {}
    for name, edges in (("clean", loops), ("mixed", sorted(loops + wrong, key=lambda e: e.query))):
        g = PoseGraph()
        by_query: dict[int, list] = {}
        for e in edges:
            by_query.setdefault(e.query, []).append(e)
        for i in range(len(gt)):
            g.add_keyframe(i, stamps[i], odom[i])
            for e in by_query.get(i, []):
                try:
                    g.add_loop(e.query, e.match, e.relative_pose_match_query, e.covariance)
                except Rejected:
                    pass
        assert g.n_segments == 1 and g.counts["odometry_jump"] == 0
        results[name] = ate(g.trajectory()[2], gt).rmse
    assert results["mixed"] <= 1.05 * results["clean"]
    assert results["clean"] < ate(odom, gt).rmse
