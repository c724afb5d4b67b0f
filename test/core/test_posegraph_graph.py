"""The keyframe pose graph: loops correct drift, edge convention, incremental == batch, files."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from airloop_core.geometry import pose_to_matrix, relative_pose
from airloop_core.metrics.ate import ate
from airloop_core.posegraph import PoseGraph, Rejected, read_tum
from bags_tools.synth import world
from bags_tools.synth.loops import true_loops, wrong_loops

SPACING = 10  # one keyframe every 10 frames (~0.8 m) of a 500-frame route


def _route(seed=0, name="meadow_summer", frames=500):
    gt, tr = world.route_odometry(seed, name, frames)
    idx = np.arange(0, frames, SPACING)
    return gt[idx], tr.poses[idx], tr.pose_covariance[idx], 1000.0 + idx * 0.1


def _run(graph, gt, odom, cov, stamps, loops):
    by_query = {}
    for e in loops:
        by_query.setdefault(e.query, []).append(e)
    for i in range(len(gt)):
        graph.add_keyframe(i, stamps[i], odom[i], cov[i])
        for e in by_query.get(i, []):
            graph.add_loop(e.query, e.match, e.relative_pose_match_query, e.covariance,
                           query_stamp=stamps[e.query], match_stamp=stamps[e.match])
    return graph


@pytest.fixture(scope="module")
def scenario():
    gt, odom, cov, stamps = _route()
    loops = true_loops(gt, np.random.default_rng(0))
    return gt, odom, cov, stamps, loops


def test_true_loops_at_least_halve_the_drift(scenario):
    gt, odom, cov, stamps, loops = scenario
    assert len(loops) >= 5
    g = _run(PoseGraph(), gt, odom, cov, stamps, loops)
    ids, st, est = g.trajectory()
    assert ids.tolist() == list(range(len(gt)))
    np.testing.assert_array_equal(st, stamps)
    raw = ate(odom, gt).rmse
    assert raw >= 1.0
    assert ate(est, gt).rmse <= 0.5 * raw
    assert g.n_loops == len(loops) and not g.counts
    # map <- odom maps the newest keyframe's odometry pose onto its optimised pose
    T = pose_to_matrix(g.map_to_odom()) @ pose_to_matrix(odom[-1])
    np.testing.assert_allclose(T, pose_to_matrix(est[-1]), atol=1e-9)


def test_a_loop_edge_means_T_world_query_equals_T_world_match_times_T_match_query():
    # Odometry is exact for keyframes 0..2 and wrong for 3; a confident loop 1 -> 3
    # carrying the true T_match_query must move 3 to its true pose.
    truth = [np.array([x, y, 0, 0, 0, np.sin(a / 2), np.cos(a / 2)])
             for x, y, a in ((0, 0, 0), (1, 0, 0.3), (2, 0.5, 0.6), (2.5, 1.5, 1.2))]
    odom = [p.copy() for p in truth]
    odom[3] = odom[3] + np.array([0.4, -0.3, 0, 0, 0, 0, 0])
    g = PoseGraph(robust_kernel="none")
    for i, p in enumerate(odom):
        g.add_keyframe(10 + i, float(i), p, np.zeros(36) if i == 0 else None)
    g.add_loop(13, 11, relative_pose(truth[1], truth[3]), np.eye(6) * 1e-8)
    _, _, est = g.trajectory()
    np.testing.assert_allclose(est[3, :3], truth[3][:3], atol=1e-3)
    edges = [e for e in g.edges() if e[0] == "loop"]
    assert [(e[1], e[2]) for e in edges] == [(11, 13)]  # from = match, to = query


def test_incremental_result_equals_a_batch_optimisation(scenario):
    gt, odom, cov, stamps, loops = scenario
    g = _run(PoseGraph(robust_kernel="none"), gt, odom, cov, stamps, loops)
    graph = gtsam.NonlinearFactorGraph()
    for kind, a, b, p, c in g.edges():
        graph.add(g._factor(kind, a, b, p, c))  # keyframe ids == indices here
    values = gtsam.Values()
    for i, p in enumerate(odom):
        values.insert(i, gtsam.Pose3(gtsam.Rot3.Quaternion(p[6], p[3], p[4], p[5]), gtsam.Point3(*p[:3])))
    batch = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    _, _, est = g.trajectory()
    ref = np.array([batch.atPose3(i).translation() for i in range(len(odom))])
    np.testing.assert_allclose(est[:, :3], ref, atol=2e-3)


def test_robust_kernel_survives_false_loops_that_wreck_plain_least_squares(scenario):
    gt, odom, cov, stamps, loops = scenario
    bad = wrong_loops(gt, max(1, len(loops) // 5), np.random.default_rng(1))
    off = {"consistency_gate": None}  # the kernel alone
    clean = ate(_run(PoseGraph(**off), gt, odom, cov, stamps, loops).trajectory()[2], gt).rmse
    mixed = sorted(loops + bad, key=lambda e: e.query)
    robust = ate(_run(PoseGraph(**off), gt, odom, cov, stamps, mixed).trajectory()[2], gt).rmse
    plain = ate(_run(PoseGraph(robust_kernel="none", **off), gt, odom, cov, stamps, mixed).trajectory()[2], gt).rmse
    assert robust <= 1.25 * clean + 0.05
    assert plain > 2 * robust


def test_consistency_gate_refuses_false_loops_and_keeps_true_ones(scenario):
    gt, odom, cov, stamps, loops = scenario
    bad = wrong_loops(gt, max(1, len(loops) // 5), np.random.default_rng(1))
    g = PoseGraph(robust_kernel="none")
    refused = []
    by_query = {}
    for e in sorted(loops + bad, key=lambda e: e.query):
        by_query.setdefault(e.query, []).append(e)
    for i in range(len(gt)):
        g.add_keyframe(i, stamps[i], odom[i], cov[i])
        for e in by_query.get(i, []):
            try:
                g.add_loop(e.query, e.match, e.relative_pose_match_query, e.covariance)
            except Rejected as r:
                assert r.reason == "loop_inconsistent"
                refused.append(e)
    assert {(e.query, e.match) for e in refused} == {(e.query, e.match) for e in bad}
    assert g.n_loops == len(loops) and g.counts["loop_inconsistent"] == len(bad)


def test_odometry_reset_starts_a_new_segment_that_a_loop_joins():
    truth = [np.array([float(i), 0, 0, 0, 0, 0, 1]) for i in range(8)]
    odom = [p.copy() for p in truth[:4]] + [p - np.array([50.0, 0, 0, 0, 0, 0, 0]) for p in truth[4:]]
    g = PoseGraph(robust_kernel="none")
    for i, p in enumerate(odom):
        g.add_keyframe(i, float(i), p)  # 1 m/s, then a 50 m jump: a reset
    assert g.counts["odometry_jump"] == 1 and g.n_segments == 2
    _, _, est = g.trajectory()
    # Anchored where the last correction (identity) puts it, and chained by odometry after.
    np.testing.assert_allclose(est[4:, 0], [-46, -45, -44, -43], atol=1e-6)
    # One loop between untied segments: nothing in the graph can check it, so it waits for a
    # second one. An inconsistent second loop (claims keyframe 6 is 3 m off) does not vouch for it.
    assert g.add_loop(5, 3, relative_pose(truth[3], truth[5]), np.eye(6) * 1e-6) == "held"
    assert g.add_loop(6, 2, relative_pose(truth[2], truth[6]) + [3.0, 0, 0, 0, 0, 0, 0], np.eye(6) * 1e-6) == "held"
    assert g.n_loops == 0 and g.n_held == 2 and g.counts["loop_held"] == 2
    np.testing.assert_allclose(g.trajectory()[2][4:, 0], [-46, -45, -44, -43], atol=1e-6)
    # A consistent one (given the other way round: match in the newer segment) releases the first.
    assert g.add_loop(1, 7, relative_pose(truth[7], truth[1]), np.eye(6) * 1e-6) == "added"
    assert g.n_loops == 2 and g.n_held == 1
    _, _, est = g.trajectory()
    np.testing.assert_allclose(est[:, 0], np.arange(8.0), atol=1e-3)
    np.testing.assert_allclose(g.map_to_odom()[:3], [50.0, 0, 0], atol=1e-3)
    g.add_keyframe(8, 8.0, truth[0], reset=True)
    assert g.counts["odometry_reset"] == 1 and g.n_segments == 3


def test_writes_tum_and_g2o_that_read_back(tmp_path, scenario):
    gt, odom, cov, stamps, loops = scenario
    g = _run(PoseGraph(), gt, odom, cov, stamps, loops[:3])
    tum = g.write_tum(tmp_path / "traj.tum")
    st, poses = read_tum(tum)
    ids, st_ref, est = g.trajectory()
    np.testing.assert_allclose(st, st_ref, atol=1e-9)
    np.testing.assert_allclose(poses, est, atol=1e-6)
    path = g.write_g2o(tmp_path / "graph.g2o")
    graph, values = gtsam.readG2o(str(path), True)  # an independent reader
    assert values.size() == len(gt)
    assert graph.size() == len(gt) - 1 + 3
    np.testing.assert_allclose(values.atPose3(int(ids[-1])).translation(), est[-1, :3], atol=1e-6)
    edges = [e for e in g.edges() if e[0] != "prior"]
    for k in (0, len(edges) - 1):
        f = graph.at(k)
        kind, a, b, p, c = edges[k]
        assert (f.keys()[0], f.keys()[1]) == (a, b)
        R = f.noiseModel().R()
        from airloop_core.posegraph import gtsam_to_ros
        np.testing.assert_allclose(gtsam_to_ros(np.linalg.inv(R.T @ R)), c, rtol=1e-5, atol=1e-12)
    assert not list(tmp_path.glob(".*tmp"))


def test_a_fast_pivot_on_the_spot_is_not_an_odometry_reset():
    # a quarter turn between keyframes 0.2 s apart (7.9 rad/s), as the synthetic world's corners
    g = PoseGraph()
    for i in range(4):
        h = (np.pi / 4) * i  # yaw i * 90 deg as a quaternion about z
        g.add_keyframe(i, 0.2 * i, np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.sin(h), np.cos(h)]))
    assert g.counts["odometry_jump"] == 0 and g.n_segments == 1
    assert sum(e[0] == "odom" for e in g.edges()) == 3
