"""The node over DDS: candidates exactly at revisits (ground truth from poses), outputs, sim time."""

from __future__ import annotations

import math

import numpy as np

from airloop_ros.testing import circle_route, drive, latest_status, wait_for, wait_matched, wait_settled


def ground_truth(route, exclude_s, exclude_n, dist=0.1, yaw_deg=10.0):
    """query index -> set of earlier indices at the same pose outside the exclusion window."""
    gt = {}
    for i, (ti, pi, _, _) in enumerate(route):
        yi = 2 * math.atan2(pi[5], pi[6])
        same = set()
        for j in range(max(0, i - exclude_n) if exclude_n else i):
            tj, pj = route[j][0], route[j][1]
            yj = 2 * math.atan2(pj[5], pj[6])
            dyaw = abs((math.degrees(yi - yj) + 180) % 360 - 180)
            if ti - tj > exclude_s and np.linalg.norm(pi[:3] - pj[:3]) < dist and dyaw < yaw_deg:
                same.add(j)
        gt[i] = same
    return gt


def test_candidates_at_revisits_and_nowhere_else(ros):
    node = ros.airloop(training__enabled=False, output__lio_sam__enabled=True, output__markers__enabled=True)
    probe = ros.probe()
    eng = node.engine
    outputs = ("/airloop_node/loop_candidates", "/lio_loop/loop_closure_detection", "/airloop_node/loop_markers")
    # reliable but volatile: anything published before the probe's readers matched would be lost
    wait_for(lambda: all(node.count_subscribers(t) >= 1 for t in outputs), 20, "discovery of the outputs")
    route = circle_route(n_places=16, laps=2.0, t0_s=1000.0)
    drive(probe, eng, route)
    wait_for(lambda: eng.stats.counts().get("keyframes", 0) == len(route), 30, "all keyframes")
    wait_settled(eng)
    n_cand = eng.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == n_cand and len(probe.got(probe.lio)) == n_cand
             and len(probe.got(probe.markers)) == n_cand, 20, "candidates delivered")

    gt = ground_truth(route, exclude_s=5.0, exclude_n=3)
    # keyframe ids are 0.. in route order (every frame is a keyframe on this route)
    got = {(int(c.query_keyframe_id), int(c.match_keyframe_id)) for c in probe.got(probe.candidates)}
    expected = {(i, j) for i, js in gt.items() for j in js}
    assert len(expected) == 16  # the whole second lap revisits the first
    assert got == expected
    stamps = {i: int(round(r[0] * 1e9)) for i, r in enumerate(route)}
    for c in probe.got(probe.candidates):
        q, m = int(c.query_keyframe_id), int(c.match_keyframe_id)
        ns = c.header.stamp.sec * 10**9 + c.header.stamp.nanosec
        assert ns == stamps[q] and c.header.frame_id == "camera"
        assert c.query_stamp == c.header.stamp
        assert c.match_stamp.sec * 10**9 + c.match_stamp.nanosec == stamps[m]
        assert 0.996 <= c.similarity <= 1.0
        assert c.environment == "default" and c.model_version == 0 and not c.verified
        assert c.relative_pose_match_query.orientation.w == 1.0 and not np.any(c.covariance)
    lio = sorted((round(m.data[0], 6), round(m.data[1], 6)) for m in probe.got(probe.lio))
    assert lio == sorted((round(route[q][0], 6), round(route[m][0], 6)) for q, m in expected)
    for arr in probe.got(probe.markers):
        mk = arr.markers[0]
        assert mk.header.frame_id == "odom" and len(mk.points) == 2
        # a true revisit: both ends of the edge at the same place
        assert math.hypot(mk.points[0].x - mk.points[1].x, mk.points[0].y - mk.points[1].y) < 1e-6
    wait_for(lambda: (latest_status(probe, "retrieval") or {}).get("keyframes") == str(len(route)), 10,
             "diagnostics with all keyframes")
    d = latest_status(probe, "retrieval")
    assert d["candidates"] == str(len(expected)) and d["database_size"] == str(len(route))


def test_sim_time_replay_with_clock(ros):
    node = ros.airloop(training__enabled=False, use_sim_time=True, diagnostics__period_s=0.5)
    probe = ros.probe()
    eng = node.engine
    wait_for(lambda: probe.count_subscribers("/clock") > 0, 20, "node subscribed to /clock")
    wait_matched(node, probe)
    route = circle_route(n_places=8, laps=1.5, t0_s=50.0)
    t_last = 0
    for i, (stamp, pose, k, v) in enumerate(route):
        t_last = int(round(stamp * 1e9))
        probe.clock(t_last)
        drive(probe, eng, [(stamp, pose, k, v)])
    # keep the clock ticking (the timer fires on sim time) until diagnostics show every keyframe
    clock = [t_last]

    def sim_diag():
        clock[0] += 100_000_000
        probe.clock(clock[0])
        d = latest_status(probe, "retrieval")
        return d is not None and d["keyframes"] == str(len(route))
    wait_for(sim_diag, 20, "diagnostics in sim time")
    d = latest_status(probe, "retrieval")
    assert 50 * 10**9 <= d["_stamp_ns"] <= clock[0]  # node clock follows /clock, not the wall clock
    assert node.get_clock().now().nanoseconds <= clock[0]
    wait_settled(eng)
    n_cand = eng.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == n_cand, 10, "candidates")
    got = {(int(c.query_keyframe_id), int(c.match_keyframe_id)) for c in probe.got(probe.candidates)}
    assert got == {(i, i - 8) for i in range(8, 12)}
    for c in probe.got(probe.candidates):
        assert c.header.stamp.sec < 100  # sim stamps copied from the images
