"""Two sessions over DDS: yesterday's meadow saved, today's drive over the same places started from it.

Session 1: airloop_node and airloop_pose_graph run the first stretch of the synthetic summer
meadow (odometry = ground truth, so yesterday's map frame is the world's); both save their state.
Session 2, a day later: a new node from yesterday's state file and a new backend from
yesterday's graph folder drive today's route over yesterday's places from other poses, with an
odometry that starts 20 m and 30 deg away (today's odometry frame is not yesterday's). The node
finds verified loops against yesterday's keyframes (retrieval across environments, the default),
the backend ties today into yesterday's map.

Today is either the later stretch of the same summer route, or the WINTER meadow (the same
layout under snow and overcast light): there ORB features do not match yesterday's, and the
loops are verified from depth geometry alone (the verifier's depth-registration fallback, on the
depth samples saved with yesterday's keyframes).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.srv import SaveState  # noqa: E402

from airloop_core.geometry import as_pose, matrix_to_pose, pose_to_matrix, quat_normalize, relative_pose  # noqa: E402
from airloop_core.groundtruth import pose_differences  # noqa: E402
from airloop_core.verification import FeatureExtractor, Verifier, VerifierConfig  # noqa: E402
from airloop_ros.testing import wait_for  # noqa: E402
from airloop_ros.testing.sensors import Sensors, ns  # noqa: E402
from airloop_ros.testing.sensors import drive_frames as drive  # noqa: E402
from airloop_ros.testing.sensors import verifying_params as node_params  # noqa: E402
from bags_tools.synth import world  # noqa: E402

DAY = 86400.0
SEED = 5


def _offset_pose(T, pose):
    return matrix_to_pose(T @ pose_to_matrix(pose))


def _revisits(yesterday, run, limit):
    """Frames of ``run`` within 1.5 m and 20 deg of one of yesterday's, a day later."""
    pos = np.array([r.pose for r in yesterday])
    out = []
    for r in run:
        d, dyaw = pose_differences(pos, r.pose)
        if np.min(d + 100 * (dyaw >= 20)) < 1.5:
            out.append(dataclasses.replace(r, stamp=r.stamp + DAY))
    assert len(out) >= 20, "the two drives share places"
    return out[:limit]


@pytest.fixture(scope="module")
def winter_day():
    yesterday = list(world.generate(SEED, ["meadow_summer"], 240))[::2]
    return yesterday, _revisits(yesterday, world.generate(SEED, ["meadow_winter"], 240), 30)


@pytest.fixture(scope="module")
def summer_day():
    run = list(world.generate(SEED, ["meadow_summer"], 480))
    yesterday = run[:240:2]
    # today: the rest of the route where it passes yesterday's places
    return yesterday, _revisits(yesterday, run[240:], 40)


def _backend(ros, name, **params):
    from rclpy.parameter import Parameter

    from airloop_ros.backend.pose_graph_node import PoseGraphNode
    overrides = [Parameter(k.replace("__", "."), value=v) for k, v in params.items()]
    return ros.add(PoseGraphNode(name, context=ros.context, parameter_overrides=overrides))


def _yesterday(ros, summer, params, day1_graph):
    """Session 1 over DDS: the node and its backend drive ``summer``; the state and the graph are saved.

    Returns (probe, keyframes, keyframes published, candidates received)."""
    node = ros.airloop(**params)
    backend = _backend(ros, "airloop_pose_graph", output__dir=str(day1_graph))
    probe = ros.probe()
    s = Sensors(probe, node)
    s.camera_info(summer[0].K)
    wait_for(lambda: node.engine.verifier._camera is not None, 20, "CameraInfo taken")
    drive(s, node.engine, summer)
    n1 = node.engine.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == n1, 20, "yesterday's candidates delivered")
    published = node.engine.stats.counts()["keyframes"] - node.engine.stats.counts().get("keyframes_without_pose", 0)
    wait_for(lambda: len(s.keyframes) == published and backend.status().get("graph_keyframes") == published, 20,
             "yesterday's keyframes in the graph")
    r = probe.call(SaveState, "save_state", path="", include_memory=True)
    assert r.success, r.message
    backend.write_outputs(day1_graph)
    ros.remove(node)
    ros.remove(backend)
    return probe, node.engine.stats.counts()["keyframes"], published, len(probe.got(probe.candidates))


@pytest.mark.parametrize("today_env", ["meadow_summer", "meadow_winter"])
def test_today_finds_verified_loops_to_yesterday_and_the_backend_ties_today_into_yesterdays_map(ros, request, tmp_path,
                                                                                                today_env):
    summer, fog = request.getfixturevalue("summer_day" if today_env == "meadow_summer" else "winter_day")
    state = tmp_path / "state.ckpt"
    day1_graph = tmp_path / "day1_graph"
    params = node_params(state_path=str(state), environment__initial="meadow_summer",
                         retrieval__exclude_recent_s=5.0, verification__top_k=5)
    # ---- session 1
    probe, k1, published, c1 = _yesterday(ros, summer, params, day1_graph)
    day1 = {ns(x) for x in summer}

    # ---- session 2: another process would do the same; a fresh node and backend here
    node = ros.airloop(**{**params, "environment__initial": f"{today_env}_day2", "load_on_start": True})
    assert len(node.engine.retrieval.db) == k1  # yesterday's keyframes are searchable
    backend = _backend(ros, "airloop_pose_graph", graph__load_dir=str(day1_graph))
    assert backend.status()["session_keyframes_loaded"] == published
    old_loops = backend.status()["loops_added"]  # yesterday's, loaded with its graph
    s = Sensors(probe, node)
    s.camera_info(fog[0].K)
    wait_for(lambda: node.engine.verifier._camera is not None, 20, "CameraInfo taken")
    T = pose_to_matrix(as_pose([20.0, -5.0, 0.0, 0.0, 0.0, np.sin(np.pi / 12), np.cos(np.pi / 12)]))
    today = [dataclasses.replace(x, pose=_offset_pose(T, x.pose)) for x in fog]
    truth = {ns(x): x.pose for x in fog} | {ns(x): x.pose for x in summer}
    drive(s, node.engine, today)
    n = node.engine.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == c1 + n, 20, "today's candidates delivered")
    cross = [c for c in probe.got(probe.candidates) if c.verified and ns_of(c.match_stamp) in day1
             and ns_of(c.query_stamp) not in day1]
    assert len(cross) >= 2, f"verified loops to yesterday ({n} candidates in all)"
    errors = []
    for c in cross:  # body-frame relative pose: the odometry offset does not enter it
        gt = relative_pose(truth[ns_of(c.match_stamp)], truth[ns_of(c.query_stamp)])
        p, o = c.relative_pose_match_query.position, c.relative_pose_match_query.orientation
        errors.append(np.linalg.norm([p.x - gt[0], p.y - gt[1], p.z - gt[2]]))
        dq = abs(float(np.dot(quat_normalize([o.x, o.y, o.z, o.w]), quat_normalize(gt[3:]))))
        assert np.degrees(2 * np.arccos(min(1.0, dq))) < 5.0
    # every one the right place (a wrong loop is metres off), most of them to centimetres
    assert max(errors) < 1.0 and np.median(errors) < 0.3, errors
    if today_env == "meadow_winter":  # the features do not match under snow: depth geometry verified them
        assert node.engine.stats.counts().get("verification_mode.depth", 0) >= 1
        recs = {ns(x): x for x in fog} | {ns(x): x for x in summer}
        ext, features_only = FeatureExtractor(), Verifier(VerifierConfig(depth_fallback=False))
        by_depth = 0
        for c in cross:
            q, m = (ext.extract(recs[ns_of(t)].image, recs[ns_of(t)].depth) for t in (c.query_stamp, c.match_stamp))
            if not features_only.verify(q, m, fog[0].K).accepted:
                r = Verifier().verify(q, m, fog[0].K)
                assert r.accepted and r.mode == "depth", (r.reason, r.mode)
                by_depth += 1
        assert by_depth >= 1, "a loop verified across seasons that the features alone refuse"
    c2 = node.engine.stats.counts()  # this process's keyframes: today's only
    k2 = published + c2["keyframes"] - c2.get("keyframes_without_pose", 0)
    wait_for(lambda: backend.status().get("graph_keyframes") == k2 and backend.status()["loops_added"] >= old_loops + 2,
             20, "today's keyframes and loops in the graph")
    st = backend.status()
    assert st["session_start"] == 1 and st["segments"] == 2
    # today's optimised keyframes lie in yesterday's (the world's) frame, not 20 m off
    ids, stamps, poses = backend.graph.trajectory()
    new = stamps > world.DEFAULT_START_STAMP + DAY / 2
    keys = np.array(sorted(truth))
    err = [np.linalg.norm(p[:3] - truth[int(keys[np.argmin(np.abs(keys - int(round(t * 1e9))))])][:3])
           for t, p in zip(stamps[new], poses[new])]
    assert np.median(err) < 0.5, f"today's keyframes are {np.median(err):.2f} m (median) from the truth"


def ns_of(t) -> int:
    return t.sec * 10**9 + t.nanosec


def _winter_session(ros, tmp_path, winter_day):
    """Yesterday's summer session over DDS, then today's node (from its state) and backend (from its graph)
    ready for the winter drive. Returns (probe, node, sensors, published, candidates of yesterday)."""
    summer, winter = winter_day
    state, day1_graph = tmp_path / "state.ckpt", tmp_path / "day1_graph"
    # the shipped top_k: appearance finds a few loops across seasons, enough to tie today in
    params = node_params(state_path=str(state), environment__initial="meadow_summer",
                         retrieval__exclude_recent_s=5.0, verification__top_k=3)
    probe, _, published, c1 = _yesterday(ros, summer, params, day1_graph)
    node = ros.airloop(**{**params, "environment__initial": "meadow_winter_day2", "load_on_start": True})
    assert node.engine.proximity.session_first_id == published and node.engine.status()["proximity.tied_in"] is False
    _backend(ros, "airloop_pose_graph", graph__load_dir=str(day1_graph))  # it answers each keyframe with map poses
    s = Sensors(probe, node)
    s.camera_info(winter[0].K)
    wait_for(lambda: node.engine.verifier._camera is not None, 20, "CameraInfo taken")
    return probe, node, s, published, c1


def _drive_winter(s, eng, winter):
    """Today's winter frames, one at a time, in an odometry frame 20 m and 30 deg off yesterday's; after each
    keyframe, as on a robot at 10 Hz, the backend's answer (map poses) reaches the node before the next.
    Yields after each frame."""
    T = pose_to_matrix(as_pose([20.0, -5.0, 0.0, 0.0, 0.0, np.sin(np.pi / 12), np.cos(np.pi / 12)]))
    for r in [dataclasses.replace(x, pose=_offset_pose(T, x.pose)) for x in winter]:
        msgs = eng.stats.counts().get("map_pose_messages", 0)
        before = eng.stats.counts().get("keyframes", 0)
        drive(s, eng, [r])
        if eng.stats.counts().get("keyframes", 0) > before:
            wait_for(lambda: eng.stats.counts().get("map_pose_messages", 0) > msgs, 20, "map poses back at the node")
        yield


def test_once_tied_in_the_node_proposes_yesterdays_keyframes_near_todays_map_pose(ros, tmp_path, winter_day):
    """Proximity loops: after the backend ties today's winter drive into yesterday's summer map (from the
    first verified loops), the node proposes yesterday's keyframes near today's map pose whatever their
    descriptor similarity; they are verified (depth geometry across seasons), published with source
    'proximity', and they are the right places."""
    summer, winter = winter_day
    probe, node, s, published, c1 = _winter_session(ros, tmp_path, winter_day)
    first, day1, eng = published, {ns(x) for x in summer}, node.engine
    for _ in _drive_winter(s, eng, winter):
        pass
    n = eng.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == c1 + n, 20, "today's candidates delivered")
    st = eng.status()
    assert st["proximity.tied_in"] is True and st["proximity.tie_ins"] == 1
    assert 0 <= st["proximity.keyframes_until_tie_in"] < st["proximity.session_keyframes"]
    assert st["proximity.older_keyframes_placed"] == published
    near = [c for c in probe.got(probe.candidates)[c1:] if c.source == "proximity"]
    assert all(c.source in ("appearance", "proximity") for c in probe.got(probe.candidates))
    assert len(near) >= 3, f"proximity candidates ({st['proximity.proposals']} proposed)"
    truth = {ns(x): x.pose for x in winter} | {ns(x): x.pose for x in summer}
    for c in near:
        assert c.verified and ns_of(c.match_stamp) in day1 and c.match_keyframe_id < first
        gt = relative_pose(truth[ns_of(c.match_stamp)], truth[ns_of(c.query_stamp)])
        p = c.relative_pose_match_query.position
        assert np.linalg.norm([p.x - gt[0], p.y - gt[1], p.z - gt[2]]) < 0.5
    assert st["counts"].get("verifications_proximity_accepted", 0) == len(near)
    # bounded: never more proposals than keyframes after the tie-in allow (and before it, the hypotheses')
    after = st["proximity.session_keyframes"] - st["proximity.keyframes_until_tie_in"]
    tied_proposals = st["proximity.proposals"] - st["proximity.hypothesis_proposals"]
    assert tied_proposals <= after * eng.p["proximity.max_per_keyframe"]


def _close_appearance_gates(probe, by_rank_too: bool = True):
    """Over DDS (ros2 param set): no appearance match passes the similarity gates any more, within today or
    across; ``by_rank_too``: the older sessions' best by rank (retrieval.older_session_top_k) off too."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    one = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=1.0)
    none = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=0)
    r = probe.call(SetParameters, "set_parameters", parameters=[
        ParameterMsg(name=n, value=one)
        for n in ("retrieval.min_similarity", "retrieval.min_similarity_other_environment")]
        + ([ParameterMsg(name="retrieval.older_session_top_k", value=none)] if by_rank_too else []))
    assert all(x.successful for x in r.results), [x.reason for x in r.results]


def test_one_loop_before_the_tie_in_places_today_and_its_proposals_find_the_loop_that_ties_it(ros, tmp_path,
                                                                                               winter_day):
    """proximity.hypothesis_keyframes: the backend holds a first loop to yesterday until a second, consistent
    one comes. Here appearance retrieval is switched off (both similarity gates at 1.0, over DDS) as soon as
    the first verified loop to yesterday has made a hypothesis, with today still untied: every later loop can
    only come from the proposals near where that loop puts today, and they tie the session in."""
    summer, winter = winter_day
    probe, node, s, published, c1 = _winter_session(ros, tmp_path, winter_day)
    day1, eng = {ns(x) for x in summer}, node.engine
    closed_at = None  # candidates received when the gates closed
    for _ in _drive_winter(s, eng, winter):
        if closed_at is None and eng.status()["proximity.hypotheses"] >= 1:
            _close_appearance_gates(probe)
            wait_for(lambda: eng.verifier.pending() == 0, 60, "verification of the keyframes queued before")
            n = eng.stats.counts().get("candidates", 0)
            wait_for(lambda: len(probe.got(probe.candidates)) == c1 + n, 20, "candidates so far delivered")
            closed_at = len(probe.got(probe.candidates))
            assert eng.status()["proximity.tied_in"] is False, "appearance alone tied today in: nothing to show"
    assert closed_at is not None, "no verified loop to yesterday: no hypothesis"
    n = eng.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == c1 + n, 20, "today's candidates delivered")
    st = eng.status()
    later = probe.got(probe.candidates)[closed_at:]
    assert all(c.source == "proximity" for c in later), [c.source for c in later]  # the gates held
    assert st["proximity.hypothesis_proposals"] >= 1 and st["proximity.tied_in"] is True, st
    truth = {ns(x): x.pose for x in winter} | {ns(x): x.pose for x in summer}
    assert later and all(c.verified and ns_of(c.match_stamp) in day1 for c in later)
    for c in later:  # the right places
        gt = relative_pose(truth[ns_of(c.match_stamp)], truth[ns_of(c.query_stamp)])
        p = c.relative_pose_match_query.position
        assert np.linalg.norm([p.x - gt[0], p.y - gt[1], p.z - gt[2]]) < 0.5


def test_before_the_tie_in_yesterdays_best_by_rank_are_verified_whatever_the_gates(ros, tmp_path, winter_day):
    """retrieval.older_session_top_k: with both similarity gates closed over DDS before today's first frame
    (as a model whose scale training moved sees them), yesterday's best matches by rank alone still reach the
    verifier while today is untied; they are verified across the season, published with source
    'appearance', the right places, and they tie today in."""
    summer, winter = winter_day
    probe, node, s, published, c1 = _winter_session(ros, tmp_path, winter_day)
    day1, eng = {ns(x) for x in summer}, node.engine
    _close_appearance_gates(probe, by_rank_too=False)
    for _ in _drive_winter(s, eng, winter):
        pass
    n = eng.stats.counts().get("candidates", 0)
    wait_for(lambda: len(probe.got(probe.candidates)) == c1 + n, 20, "today's candidates delivered")
    st, counts = eng.status(), eng.stats.counts()
    today = probe.got(probe.candidates)[c1:]
    by_rank = [c for c in today if c.source == "appearance"]
    assert by_rank and all(c.verified and ns_of(c.match_stamp) in day1 for c in by_rank)  # the gates held today's out
    assert counts["verifications_older_session_accepted"] >= len(by_rank) >= 1
    assert counts["older_session_proposals"] >= counts["verifications_older_session"] > len(by_rank)
    truth = {ns(x): x.pose for x in winter} | {ns(x): x.pose for x in summer}
    for c in today:  # the right places, whichever way they were proposed
        gt = relative_pose(truth[ns_of(c.match_stamp)], truth[ns_of(c.query_stamp)])
        p = c.relative_pose_match_query.position
        assert np.linalg.norm([p.x - gt[0], p.y - gt[1], p.z - gt[2]]) < 0.5
    assert st["proximity.tied_in"] is True, st
    from airloop_ros.loop_node.diagnostics import proximity_status
    shown = {kv.key: kv.value for kv in proximity_status("airloop", st).values}
    assert shown["accepted_older_session"] == str(counts["verifications_older_session_accepted"])
