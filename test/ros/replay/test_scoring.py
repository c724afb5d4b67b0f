"""Scoring a replay against hand-worked data: candidates, retrieval recall, the matched gate, verified pose
error, ATE per environment, keyframes posed off the bag odometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.geometry import matrix_to_pose, pose_error, pose_to_matrix, relative_pose
from airloop_core.metrics.ate import ate
from airloop_ros.replay.bag_replay import Match
from airloop_ros.replay.scoring import (
    evaluate,
    evaluate_verified,
    matched_gate,
    odometry_mismatch,
    retrieval_recall,
    trajectory_ate,
)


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


def test_retrieval_recall_hand_worked():
    # k2's only older match (k1 is its excluded neighbour) is k0, true but at cos 50 deg < 0.8; k4
    # (true: k1) is closest to k2 (wrong), k1 second; k7's only older match (k6 excluded) is k5, true.
    angles = [0, 30, 50, 180, 45, 0, 90, 10]
    desc = np.array([unit(a) for a in angles]) * 3.0   # not unit length: normalised inside

    def rr(d, k=2, min_similarity=0.8, thresholds=()):
        return retrieval_recall(KFS, d, k=k, min_similarity=min_similarity, gt_dist=1.0, gt_yaw_deg=30,
                                exclude_s=10, exclude_n=1, thresholds=thresholds)
    res = rr(desc)
    assert res["A"] == {"revisits": 2, "recall_at_1": 0.5, "recall_at_k": 1.0, "retrievable": 0.5}
    assert res["B"] == {"revisits": 1, "recall_at_1": 1.0, "recall_at_k": 1.0, "retrievable": 1.0}
    # the revisits are evaluate()'s
    ev = evaluate(KFS, [], threshold=0.5, gt_dist=1.0, gt_yaw_deg=30, exclude_s=10, exclude_n=1)
    assert {e: r["revisits"] for e, r in ev.items()} == {e: r["revisits"] for e, r in res.items()}
    k1 = rr(desc, k=1, min_similarity=-1.0)["A"]
    assert k1["recall_at_k"] == k1["recall_at_1"] == 0.5 and k1["retrievable"] == 0.5
    # retrievable at other thresholds: k2's true loop is at cos 50 deg, k4's at cos 15 deg (rank 2)
    at = rr(desc, thresholds=(0.5, 0.8, 0.99))["A"]["retrievable_at"]
    assert at == {0.5: 1.0, 0.8: 0.5, 0.99: 0.0}
    # a wrong keyframe tied with the true one ranks first; one just behind it does not
    for k2_angle, want in ((30, 0.5), (29, 1.0)):
        d = np.array([unit(a) for a in [0, 30, k2_angle, 180, 45, 0, 90, 10]])
        assert rr(d)["A"]["recall_at_1"] == want, k2_angle


def test_retrieval_recall_refuses_mismatched_input():
    with pytest.raises(ValueError, match="7 descriptors for 8 keyframes"):
        retrieval_recall(KFS, np.ones((7, 2)), 1, 0.0, 1.0, 30, 10, 1)
    with pytest.raises(ValueError, match="k must be >= 1"):
        retrieval_recall(KFS, np.ones((8, 2)), 0, 0.0, 1.0, 30, 10, 1)


def test_matched_gate_hand_worked():
    # The reference model's cosines are (cos + 1) / 2 of the plain ones (an extra constant axis):
    # a higher scale. Eligible pairs (as retrieval_recall's): k2-k0 cos 50, k3-k0 cos 180, k3-k1
    # cos 150, k4-k0 cos 45, k4-k1 cos 15, k4-k2 cos 5, k7-k5 cos 10. At 0.8 the reference passes
    # 5 of 7 ((cos 50 + 1) / 2 = 0.82); on the plain scale the 5th largest is cos 50.
    angles = [0, 30, 50, 180, 45, 0, 90, 10]
    plain = np.array([unit(a) for a in angles])
    reference = np.hstack([plain, np.ones((8, 1))])
    g = matched_gate(KFS, reference, plain, k=2, reference_threshold=0.8, gt_dist=1.0, gt_yaw_deg=30,
                     exclude_s=10, exclude_n=1)
    assert g["pairs"] == 7 and g["share"] == pytest.approx(5 / 7)
    assert g["threshold"] == pytest.approx(math.cos(math.radians(50)))
    # top-2 at the gate, over all 8 keyframes: k2 1, k4 2, k7 1; plain at 0.8 loses k2's (cos 50)
    assert g["load"] == pytest.approx({"reference": 0.5, "matched": 0.5, "unmatched": 0.375})
    with pytest.raises(ValueError, match="k must be >= 1"):
        matched_gate(KFS, reference, plain, 0, 0.8, 1.0, 30, 10, 1)
    with pytest.raises(ValueError, match="descriptors must be"):
        matched_gate(KFS, reference, plain[:7], 2, 0.8, 1.0, 30, 10, 1)


def test_pose_error_of_a_known_perturbation():
    truth = yaw_pose(1.0, 2.0, 30)
    est = matrix_to_pose(pose_to_matrix(truth) @ pose_to_matrix(yaw_pose(0.3, -0.4, 10)))
    t, r = pose_error(est, truth)
    assert t == pytest.approx(0.5) and r == pytest.approx(10.0)
    assert pose_error(truth, truth) == pytest.approx((0.0, 0.0), abs=1e-9)


def test_evaluate_verified_precision_and_pose_error():
    gt = {1: ("A", yaw_pose(0, 0, 0)), 2: ("A", yaw_pose(10, 0, 90)), 3: ("A", yaw_pose(0.5, 0.2, 5)),
          4: ("B", yaw_pose(0, 0, 0))}
    exact = tuple(relative_pose(gt[1][1], gt[3][1]))  # T_match_query, match 1, query 3
    off = tuple(matrix_to_pose(pose_to_matrix(exact) @ pose_to_matrix(yaw_pose(0.2, 0, 4))))
    matches = [Match(3, 1, 0.9, True, exact), Match(3, 1, 0.8, True, off),
               Match(2, 1, 0.95, True, tuple(relative_pose(gt[1][1], gt[2][1]))),  # 10 m apart: a false loop
               Match(3, 1, 0.7, False, None),                                      # unverified: not counted
               Match(4, 99, 0.9, True, exact)]                                     # match has no ground truth
    res = evaluate_verified(matches, gt, gt_dist=3.0, gt_yaw_deg=30)
    a, b = res["A"], res["B"]
    assert (a["verified"], a["correct"], a["unknown"]) == (3, 2, 0) and a["precision"] == pytest.approx(2 / 3)
    assert a["t_median"] == pytest.approx(0.0, abs=1e-9)  # errors 0, 0.2, 0 (the false loop's pose is exact)
    assert a["t_p95"] == pytest.approx(np.percentile([0, 0, 0.2], 95))
    assert a["r_p95"] == pytest.approx(np.percentile([0, 0, 4.0], 95))
    assert (b["verified"], b["unknown"]) == (1, 1) and math.isnan(b["precision"]) and math.isnan(b["t_median"])
    # the false loop is listed with its ground-truth offset and its (exact) pose
    (w,) = a["wrong"]
    assert w["same_environment"] and w["distance_m"] == pytest.approx(10.0) and w["yaw_deg"] == pytest.approx(90.0)
    assert w["t_err"] == pytest.approx(0.0, abs=1e-9) and b["wrong"] == []


def test_trajectory_ate_per_environment_against_the_metric():
    st, gt, odo = _drifting_square()
    rigid = pose_to_matrix(yaw_pose(5.0, -3.0, 40))
    moved = np.array([matrix_to_pose(rigid @ pose_to_matrix(p)) for p in gt])  # optimised = truth, other frame
    g_st = np.r_[st, st + 10.0]
    g_env = ["A"] * len(st) + ["B"] * len(st)
    g_pose = np.r_[gt, gt]
    # Keyframes: every 2nd frame of A, stamps a few microseconds off (TUM rounding), plus all of B.
    kf = np.r_[np.arange(0, len(st), 2), len(st) + np.arange(len(st))]
    kst = g_st[kf] + 2e-6
    opt = np.r_[moved[kf[kf < len(st)]], moved]
    odom = np.r_[odo[kf[kf < len(st)]], odo]
    res = trajectory_ate(kst, opt, odom, g_st, g_env, g_pose)
    assert set(res) == {"A", "B"} and res["A"]["n"] == len(st) // 2 and res["B"]["n"] == len(st)
    assert res["A"]["ate_opt"] == pytest.approx(0.0, abs=1e-6) and res["B"]["ate_opt"] == pytest.approx(0.0, abs=1e-6)
    a = kf[kf < len(st)]
    assert res["A"]["ate_odom"] == pytest.approx(ate(odo[a], gt[a]).rmse) and res["A"]["ate_odom"] > 0.5
    np.testing.assert_allclose(res["A"]["opt"], gt[a, :3], atol=1e-6)  # aligned onto the ground truth
    no_opt = trajectory_ate(kst, None, odom, g_st, g_env, g_pose)
    assert math.isnan(no_opt["A"]["ate_opt"]) and no_opt["A"]["opt"] is None
    assert no_opt["A"]["ate_odom"] == pytest.approx(res["A"]["ate_odom"])
    assert trajectory_ate(kst[:2], None, odom[:2], g_st, g_env, g_pose) == {}  # too few to align
    with pytest.raises(ValueError, match="stamps but"):
        trajectory_ate(kst, opt[:-1], odom, g_st, g_env, g_pose)


def test_odometry_mismatch_flags_a_keyframe_posed_off_the_bag_odometry():
    odom = {100_000_000 * k: yaw_pose(float(k), 0.0, 0) for k in range(1, 6)}
    stamps = np.array([0.1, 0.2000001, 0.3, 0.5])  # TUM-rounded stamps
    poses = np.array([odom[100_000_000][:], odom[200_000_000], yaw_pose(0, 0, 0), odom[500_000_000]])
    np.testing.assert_array_equal(odometry_mismatch(stamps, poses, odom), [False, False, True, False])
