"""airloop_core.metrics.sessions on hand-made inputs: cross-session R@1 / R@K, revisits, verified loops by
source, within-session precision, the anchored ATE."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.geometry import relative_pose
from airloop_core.metrics import sessions as S
from airloop_ros.replay.bag_replay import Match  # what a replay records of a candidate


def pose(x, y=0.0, yaw_deg=0.0):
    h = math.radians(yaw_deg) / 2
    return np.array([x, y, 0.0, 0.0, 0.0, math.sin(h), math.cos(h)])


def unit(deg):
    return [math.cos(math.radians(deg)), math.sin(math.radians(deg))]


def gt_of(poses: dict) -> dict:
    return {ns: ("meadow", p) for ns, p in poses.items()}


def test_cross_session_recall_ranks_against_older_sessions_only():
    refs = [pose(0.5), pose(10.0), pose(30.0)]
    ref_desc = [unit(30), unit(10), unit(0)]
    # q0: true ref r0 (cos 30) but r2 (cos 0) and r1 (cos 10) are closer -> rank 3
    # q1: true ref r1, identical descriptor -> rank 1
    # q2: nothing within 3 m -> not a revisit; q3 at r0's place turned round -> not a revisit
    queries = [pose(0.0), pose(10.2), pose(50.0), pose(0.0, yaw_deg=180)]
    q_desc = [unit(0), unit(10), unit(0), unit(30)]
    r = S.cross_session_recall(q_desc, queries, ref_desc, refs, k=3, gt_dist=3.0, gt_yaw=30.0)
    assert r == {"revisits": 2, "recall_at_1": 0.5, "recall_at_k": 1.0}
    r2 = S.cross_session_recall(q_desc, queries, ref_desc, refs, k=2, gt_dist=3.0, gt_yaw=30.0)
    assert r2["recall_at_k"] == 0.5
    # descriptors are compared by cosine: scaling one changes nothing
    scaled = np.array(ref_desc) * [[5.0], [0.1], [2.0]]
    assert S.cross_session_recall(q_desc, queries, scaled, refs, 3, 3.0, 30.0) == r


def test_cross_session_recall_ties_rank_the_true_ref_last_and_no_revisit_is_nan():
    refs = [pose(0.0), pose(20.0)]
    same = [[1.0, 0.0]] * 2
    r = S.cross_session_recall([[1.0, 0.0]], [pose(0.1)], same, refs, k=1, gt_dist=3.0, gt_yaw=30.0)
    assert r["recall_at_1"] == 0.0 and r["revisits"] == 1
    none = S.cross_session_recall([[1.0, 0.0]], [pose(100.0)], same, refs, k=1, gt_dist=3.0, gt_yaw=30.0)
    assert none["revisits"] == 0 and math.isnan(none["recall_at_1"]) and math.isnan(none["recall_at_k"])
    with pytest.raises(ValueError):
        S.cross_session_recall([[1.0, 0.0]], [pose(0.1)], same, refs, k=0, gt_dist=3.0, gt_yaw=30.0)


def test_revisit_stamps():
    today = {1: pose(0.0), 2: pose(40.0), 3: pose(10.0, yaw_deg=90)}
    older = {10: pose(1.0), 11: pose(10.0)}
    assert S.revisit_stamps(today, older, 3.0, 30.0) == {1}
    assert S.revisit_stamps(today, {}, 3.0, 30.0) == set()


def test_verified_loops_by_source_precision_recall_and_pose_share():
    g = gt_of({1: pose(0.0), 2: pose(10.0), 3: pose(20.0), 4: pose(30.0),       # older sessions
               11: pose(0.5), 12: pose(10.5), 13: pose(20.2), 14: pose(80.0)})   # today
    exact = lambda q, r: tuple(relative_pose(g[r][1], g[q][1]))  # noqa: E731
    off = tuple(relative_pose(g[2][1], g[12][1]) + np.array([1.0, 0, 0, 0, 0, 0, 0]))  # 1 m off
    matches = [Match(11, 1, 0.9, True, exact(11, 1), "appearance"),       # right place, right pose
               Match(12, 2, 0.9, True, off, "proximity"),                 # right place, pose 1 m off
               Match(13, 1, 0.9, True, exact(13, 1), "appearance"),       # wrong place
               Match(14, 4, 0.9, False, None, "appearance"),              # unverified: left out
               Match(13, 12, 0.9, True, exact(13, 12), "appearance"),     # within today: left out
               Match(13, 3, 0.9, True, exact(13, 3), "")]                 # an older node: no source
    revisits = {11, 12, 13}
    v = S.verified_loops(matches, g, {11, 12, 13, 14}, {1, 2, 3, 4}, revisits, 3.0, 30.0)
    assert set(v) == {"all", "appearance", "proximity", "unlabelled"}
    a = v["all"]
    assert (a["verified"], a["correct"]) == (4, 3)
    assert a["precision"] == 0.75 and a["recall"] == 1.0 and a["pose_ok"] == 0.75
    ap = v["appearance"]
    assert (ap["verified"], ap["correct"], ap["precision"]) == (2, 1, 0.5)
    assert ap["recall"] == pytest.approx(1 / 3) and ap["pose_ok"] == 1.0
    px = v["proximity"]
    assert (px["verified"], px["precision"], px["pose_ok"]) == (1, 1.0, 0.0)
    assert v["unlabelled"]["recall"] == pytest.approx(1 / 3)
    empty = S.verified_loops([], g, {11}, {1}, set(), 3.0, 30.0)
    assert empty["proximity"]["verified"] == 0 and math.isnan(empty["all"]["precision"])
    assert math.isnan(empty["all"]["recall"])


def test_within_session_precision():
    g = gt_of({1: pose(0.0), 11: pose(0.5), 12: pose(20.0), 13: pose(0.7)})
    ms = [Match(13, 11, 0.9, True), Match(12, 11, 0.9, True), Match(13, 1, 0.9, True), Match(12, 13, 0.9, False)]
    assert S.within_session_precision(ms, g, {11, 12, 13}, 3.0, 30.0) == {"verified": 2, "precision": 0.5}


def test_anchored_ate_uses_one_alignment_fitted_on_the_first_session():
    first = {int(1e9) * i for i in range(1, 6)}
    today = {int(1e9) * (100 + i) for i in range(5)}
    pts = {ns: pose(float(i % 5) * 2.0, float(i // 5) + (i % 2)) for i, ns in enumerate(sorted(first | today))}
    g = gt_of(pts)
    yaw = math.radians(30)
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    stamps = np.array(sorted(pts), dtype=np.float64) * 1e-9
    truth = np.array([pts[ns][:3] for ns in sorted(pts)])
    # the backend's map frame is the world turned and shifted: the alignment undoes it exactly
    est = (truth - [5.0, 1.0, 0.0]) @ R
    opt = np.hstack([est, np.zeros((len(est), 4))])
    odo = opt.copy()
    is_today = np.isin(np.array(sorted(pts)), list(today))
    odo[is_today, 0] += 4.0  # today's raw odometry is 4 m off in the map frame
    a_opt, a_odo = S.anchored_ate(stamps, opt, odo, g, first, today)
    assert a_opt == pytest.approx(0.0, abs=1e-9) and a_odo == pytest.approx(4.0)
    # a today that was never tied in lies wherever its own frame put it: the error stays
    untied = opt.copy()
    untied[is_today, 1] += 3.0
    assert S.anchored_ate(stamps, untied, odo, g, first, today)[0] == pytest.approx(3.0)
    assert all(math.isnan(x) for x in S.anchored_ate(stamps[:7], opt[:7], odo[:7], g, first, today))


