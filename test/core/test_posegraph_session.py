"""Multi-session graphs: yesterday's graph loaded from its files, today's session tied in by loops."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.geometry import relative_pose
from airloop_core.metrics.ate import ate, umeyama_alignment
from airloop_core.posegraph import PoseGraph, read_tum
from airloop_core.posegraph.io import read_g2o, read_session
from bags_tools.synth import world
from bags_tools.synth.loops import true_loops

SPACING = 10


def _route(name, seed=3, frames=500, t0=1000.0):
    gt, tr = world.route_odometry(seed, name, frames)
    idx = np.arange(0, frames, SPACING)
    return gt[idx], tr.poses[idx], tr.pose_covariance[idx], t0 + idx * 0.1


@pytest.fixture(scope="module")
def yesterday(tmp_path_factory):
    """The summer session with its own loops, written as the backend writes it."""
    gt, odom, cov, st = _route("meadow_summer")
    g = PoseGraph()
    loops = {e.query: e for e in true_loops(gt, np.random.default_rng(0))}
    for i in range(len(gt)):
        g.add_keyframe(i, st[i], odom[i], cov[i])
        if i in loops:
            e = loops[i]
            g.add_loop(e.query, e.match, e.relative_pose_match_query, e.covariance)
    out = g.write_session(tmp_path_factory.mktemp("day1") / "graph")
    return g, gt, out


def _load(folder) -> PoseGraph:
    g = PoseGraph()
    assert g.load_session(*read_session(folder)) == len(g)
    return g


def _loop_to_yesterday(h, n1, i, gt1, gt2, rng):
    """A verified-like loop from today's keyframe i to yesterday's nearest one when within 3 m (every third
    keyframe), 3 cm of noise; the graph's answer, or None when there is no loop for it."""
    d = np.linalg.norm(gt1[:, :3] - gt2[i, :3], axis=1)
    m = int(np.argmin(d))
    if d[m] >= 3.0 or i % 3:
        return None
    rel = relative_pose(gt1[m], gt2[i])
    rel[:3] += rng.normal(0, 0.03, 3)
    return h.add_loop(n1 + i, m, rel, np.diag([0.05 ** 2] * 3 + [np.deg2rad(1.0) ** 2] * 3))


def test_read_g2o_gives_back_what_was_written(yesterday):
    g, _, folder = yesterday
    ids, poses, edges = read_g2o(folder / "pose_graph.g2o")
    ref_ids, _, ref_poses = g.trajectory()
    np.testing.assert_array_equal(ids, ref_ids.astype(np.int64))
    np.testing.assert_allclose(poses, ref_poses, atol=1e-9)
    ref_edges = [e for e in g.edges() if e[0] != "prior"]
    assert len(edges) == len(ref_edges)
    for (a, b, p, c), (_, ra, rb, rp, rc) in zip(edges, ref_edges):
        assert (a, b) == (ra, rb)
        np.testing.assert_allclose(p, rp, atol=1e-9)
        np.testing.assert_allclose(c, rc, rtol=1e-6, atol=1e-15)


def test_a_loaded_session_keeps_its_optimised_map_and_its_loops(yesterday):
    g, gt, folder = yesterday
    h = _load(folder)
    _, _, before = g.trajectory()
    _, _, after = h.trajectory()
    # re-solved as one batch: within millimetres of the incremental estimate it was saved from
    np.testing.assert_allclose(after[:, :3], before[:, :3], atol=1e-2)
    assert h.n_loops == g.n_loops > 0 and h.n_segments == 1
    assert ate(after, gt).rmse == pytest.approx(ate(before, gt).rmse, abs=1e-3)


def test_today_starts_its_own_segment_and_loops_to_yesterday_anchor_it_in_the_old_map(yesterday):
    _, gt1, folder = yesterday
    h = _load(folder)
    n1 = len(h)
    # Today: another weather, another odometry frame (its own start), stamps a day later.
    gt2, odom2, cov2, st2 = _route("meadow_fog", t0=1000.0 + 86400.0)
    # loops today -> yesterday where today's keyframe is within 3 m / 30 deg of one of yesterday's
    rng = np.random.default_rng(1)
    added = held = 0
    for i in range(len(gt2)):
        h.add_keyframe(n1 + i, st2[i], odom2[i], cov2[i])
        out = _loop_to_yesterday(h, n1, i, gt1, gt2, rng)
        if out is not None:
            added += out == "added"
            held += out == "held"
    assert h.counts["session_start"] == 1 and h.n_segments == 2
    assert held >= 1 and added >= 5  # the first cross-session loop waits for a second, then they tie
    _, _, est = h.trajectory()
    # Today's keyframes now sit in yesterday's map frame: one alignment fitted on yesterday's
    # keyframes puts today's within a fraction of the raw odometry's error.
    R, t, _ = umeyama_alignment(est[:n1, :3], gt1[:, :3])
    today = est[n1:, :3] @ R.T + t
    err_today = np.sqrt(np.mean(np.sum((today - gt2[:, :3]) ** 2, 1)))
    raw = ate(odom2, gt2).rmse
    assert err_today < 0.5 * raw and err_today < 1.0


def test_load_session_refuses_bad_input_and_leaves_the_graph_empty(yesterday):
    _, _, folder = yesterday
    ids, poses, edges = read_g2o(folder / "pose_graph.g2o")
    st, _ = read_tum(folder / "trajectory.tum")
    cases = {
        "increase": (ids[::-1], st, poses, edges),
        "finite values": (ids, st[:-1], poses, edges),
        "not in the session": (ids, st, poses, edges + [(ids[0], 10_000, edges[0][2], edges[0][3])]),
        "pose": (ids, st, np.where(np.arange(len(ids))[:, None] == 3, np.nan, poses), edges),
    }
    for what, args in cases.items():
        g = PoseGraph()
        with pytest.raises(ValueError, match=what):
            g.load_session(*args)
        assert len(g) == 0 and g.n_loops == 0
    g = PoseGraph()
    g.add_keyframe(0, 0.0, poses[0])
    with pytest.raises(ValueError, match="empty graph"):
        g.load_session(ids, st, poses, edges)


@pytest.mark.parametrize("line, what", [
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0", "an id and 7 numbers"),
    ("EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 1", "21 information"),
    ("VERTEX_SE2 0 0 0 0", "unsupported g2o element"),
    ("VERTEX_SE3:QUAT 0 0 0 x 0 0 0 1", "not a number"),
])
def test_read_g2o_names_the_bad_line(tmp_path, line, what):
    f = tmp_path / "bad.g2o"
    f.write_text("VERTEX_SE3:QUAT 7 0 0 0 0 0 0 1\n" + line + "\n")
    with pytest.raises(ValueError, match=what) as e:
        read_g2o(f)
    assert "bad.g2o:2" in str(e.value)


def test_a_torn_or_mismatched_session_folder_is_refused_naming_the_file(yesterday, tmp_path):
    import shutil
    _, _, folder = yesterday
    torn = tmp_path / "torn"
    shutil.copytree(folder, torn)
    (torn / "odometry.tum").write_text((torn / "odometry.tum").read_text().splitlines()[0] + "\n")
    with pytest.raises(ValueError, match="odometry.tum does not match manifest.json"):
        read_session(torn)
    (torn / "manifest.json").unlink()  # an older folder without a manifest: the files must still agree
    with pytest.raises(ValueError, match="odometry.tum 1"):
        read_session(torn)
    (torn / "trajectory.tum").unlink()
    with pytest.raises(ValueError, match="trajectory.tum is missing"):
        read_session(torn)


def test_groups_a_loaded_session_is_one_group_and_today_joins_it_once_loops_tie_it_in(yesterday):
    _, gt1, folder = yesterday
    assert PoseGraph().groups().tolist() == []
    h = _load(folder)
    n1 = len(h)
    g = h.groups()
    assert g.dtype == np.int64 and g.tolist() == [0] * n1
    gt2, odom2, cov2, st2 = _route("meadow_fog", t0=1000.0 + 86400.0)
    rng = np.random.default_rng(1)
    seen_untied = outcomes = 0
    tied = False
    for i in range(len(gt2)):
        h.add_keyframe(n1 + i, st2[i], odom2[i], cov2[i])
        out = _loop_to_yesterday(h, n1, i, gt1, gt2, rng)
        if out is not None:
            outcomes += 1
            tied = tied or out == "added"  # a held loop ties nothing
        g = h.groups()
        assert len(g) == len(h) and g[:n1].tolist() == [0] * n1
        # today's segment is segment 1: its own group until a loop is accepted, then yesterday's
        assert g[n1:].tolist() == [0 if tied else 1] * (i + 1), (i, outcomes)
        seen_untied += not tied
    assert tied and seen_untied > 0 and outcomes > 1
    # a later odometry reset starts segment 2: a group of its own, the rest stays tied
    h.add_keyframe(n1 + len(gt2), st2[-1] + 1.0, odom2[-1], reset=True)
    assert h.n_segments == 3 and h.groups().tolist() == [0] * (len(h) - 1) + [2]


def _chain_session(loops):
    """A loaded session of 9 keyframes along x in 3 segments (no odometry 2 -> 3 nor 5 -> 6), plus ``loops``."""
    ids = np.arange(9)
    poses = np.array([[float(i), 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] for i in ids])
    cov = np.diag([0.01 ** 2] * 3 + [np.deg2rad(0.5) ** 2] * 3)
    edges = [(a, a + 1, relative_pose(poses[a], poses[a + 1]), cov) for a in (0, 1, 3, 4, 6, 7)]
    edges += [(a, b, relative_pose(poses[a], poses[b]), cov) for a, b in loops]
    g = PoseGraph()
    g.load_session(ids, ids.astype(float), poses, edges)
    assert g.n_segments == 3
    return g


@pytest.mark.parametrize("loops, want", [
    ([], [0, 0, 0, 1, 1, 1, 2, 2, 2]),
    ([(0, 7)], [0, 0, 0, 1, 1, 1, 0, 0, 0]),  # segment 2 joins 0; 1 stays alone
    ([(7, 0)], [0, 0, 0, 1, 1, 1, 0, 0, 0]),  # either direction
    ([(4, 8)], [0, 0, 0, 1, 1, 1, 1, 1, 1]),  # the smallest index of the union, not 0
    ([(4, 8), (7, 0)], [0] * 9),  # 1-2 then 2-0: 1 reaches 0 through 2
    ([(8, 4), (2, 6)], [0] * 9),
])
def test_groups_are_the_smallest_segment_index_of_each_union_of_loops(loops, want):
    g = _chain_session(loops)
    assert g.groups().tolist() == want
    # today's keyframe opens segment 3, untied
    g.add_keyframe(100, 100.0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    assert g.groups().tolist() == want + [3]
