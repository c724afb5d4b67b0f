"""ProximityMap: older keyframes placed from KeyframePoses, the tie-in, proposals near today's predicted map pose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.geometry import matrix_to_pose, pose_to_matrix
from airloop_core.proximity import ProximityConfig
from airloop_ros.pipeline.proximity import ProximityMap

FIRST = 100  # today's first keyframe id; ids below are older sessions'
NEWEST = 105  # today's newest keyframe the backend has placed


def pose(x: float, y: float, yaw_deg: float = 0.0, z: float = 0.0) -> np.ndarray:
    h = math.radians(yaw_deg) / 2
    return np.array([x, y, z, 0.0, 0.0, math.sin(h), math.cos(h)])


def compose(a, b) -> np.ndarray:
    return matrix_to_pose(pose_to_matrix(a) @ pose_to_matrix(b))


# Today's odometry frame sits in the older map rotated by 90 deg and shifted: T_map_odom.
T_MAP_ODOM = pose(50.0, -20.0, 90.0)
# Today's keyframes 100..105 along odometry x; the newest at odometry (2, 0).
TODAY_ODOM = {FIRST + k: pose(-3.0 + k, 0.0, 0.0) for k in range(6)}
# A new keyframe's odometry pose: predicted in the map at T_MAP_ODOM * QUERY = (49, -15), heading 100 deg.
QUERY = pose(5.0, 1.0, 10.0)
PREDICTED = compose(T_MAP_ODOM, QUERY)

# Older keyframes: id -> (map pose, group). Group 0 is the segment today gets tied to; group 5
# is another older segment that lies right where today's keyframe is predicted.
OLDER = {
    1: (pose(49.5, -15.0, 95.0), 0),  # 0.5 m
    2: (pose(49.0, -13.5, 100.0), 0),  # 1.5 m
    3: (pose(47.0, -15.0, 105.0), 0),  # 2.0 m
    4: (pose(49.0, -15.3, -80.0), 0),  # 0.3 m but looking the other way
    6: (pose(53.0, -15.0, 100.0), 0),  # 4.0 m: outside the 3.16 m disc
    8: (pose(40.0, -15.0, 100.0), 0),  # far
    20: (pose(49.1, -15.0, 100.0), 5),  # 0.1 m, nearest of all, another group
    21: (pose(48.5, -15.0, 100.0), 5),  # 0.5 m, another group
}


class Log:
    def __init__(self):
        self.lines: list[tuple[str, str]] = []

    def info(self, msg):
        self.lines.append(("info", msg))

    def warning(self, msg):
        self.lines.append(("warning", msg))


class Stats:
    def __init__(self):
        self.counts: dict[str, int] = {}

    def count(self, name, n=1):
        self.counts[name] = self.counts.get(name, 0) + n


class Scene:
    """A ProximityMap with recorders, and KeyframePoses messages built from OLDER and TODAY_ODOM."""

    def __init__(self, max_per_keyframe=2, hypothesis_keyframes=0, **cfg):
        self.drops: list[tuple[str, str]] = []
        self.log = Log()
        self.odom = dict(TODAY_ODOM)
        self.cfg = ProximityConfig(**{"base_radius_m": 3.0, "n_sigma": 3.0, "max_radius_m": 10.0, "drift_per_m": 0.05,
                                      "max_yaw_deg": 30.0, "max_per_keyframe": max_per_keyframe, **cfg})
        self.pm = ProximityMap(self.cfg, Stats(), self.log, lambda reason, detail: self.drops.append((reason, detail)),
                               session_first_id=FIRST, hypothesis_keyframes=hypothesis_keyframes)

    def message(self, today_group=0, older=None, newest_cov=None, today=None):
        """(ids, poses (n, 7), groups, newest_id, newest_cov, held): today's keyframes placed by T_MAP_ODOM."""
        older = OLDER if older is None else older
        today = sorted(TODAY_ODOM) if today is None else today
        ids = list(older) + list(today)
        poses = [older[k][0] for k in older] + [compose(T_MAP_ODOM, TODAY_ODOM[k]) for k in today]
        groups = [older[k][1] for k in older] + [today_group] * len(today)
        cov = np.zeros(36) if newest_cov is None else newest_cov
        return [np.array(ids), np.array(poses), np.array(groups), max(today), cov, np.ones(len(ids), bool)]

    def update(self, *msg):
        return self.pm.update(*msg, odom_of=self.odom.get)

    def send(self, **kw) -> int:
        return self.update(*self.message(**kw))

    def reasons(self) -> list[str]:
        return [r for r, _ in self.drops]


@pytest.fixture
def scene():
    return Scene()


def test_the_scene_is_what_the_comments_say():
    # guards the geometry the other tests rely on
    np.testing.assert_allclose(PREDICTED[:3], [49.0, -15.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(compose(T_MAP_ODOM, TODAY_ODOM[NEWEST])[:3], [50.0, -18.0, 0.0], atol=1e-12)


def test_older_keyframes_are_placed_but_nothing_is_proposed_until_tied_in(scene):
    assert scene.send(today_group=1) == len(OLDER) + len(TODAY_ODOM)  # today's own segment: not tied
    v = scene.pm.view()
    assert v["older_keyframes_placed"] == len(OLDER)  # today's keyframes are never placed in the grid
    assert v["tied_in"] is False and v["tie_ins"] == 0 and v["keyframes_until_tie_in"] == -1
    assert scene.pm.propose(QUERY) == []
    assert scene.drops == []


def test_once_tied_the_group_s_older_keyframes_near_the_predicted_map_pose_come_nearest_first():
    s = Scene(max_per_keyframe=10)
    s.send(today_group=0)
    assert s.pm.view()["tied_in"] is True
    # nearest first; 4 looks the other way, 6 and 8 are outside the disc, 20 and 21 are another group's
    assert s.pm.propose(QUERY) == [1, 2, 3]
    assert s.pm.propose(QUERY, exclude=[1]) == [2, 3]
    assert s.pm.propose(QUERY, exclude=(2, 3)) == [1]
    assert s.pm.view()["proposals"] == 3 + 2 + 1
    # without the correction (odometry taken as map) nothing would be near: the query is carried over
    assert s.pm.propose(compose(T_MAP_ODOM, QUERY)) == []
    # the query's heading counts: turned around, only keyframe 4 (heading -80) looks the same way
    assert s.pm.propose(compose(QUERY, pose(0, 0, 180.0))) == [4]
    assert s.drops == []


def test_at_most_max_per_keyframe_are_proposed(scene):
    scene.send(today_group=0)
    assert scene.pm.propose(QUERY) == [1, 2]
    assert scene.pm.propose(QUERY, exclude=[1]) == [2, 3]
    assert Scene(max_per_keyframe=1).pm.propose(QUERY) == []  # not tied in yet
    s = Scene(max_per_keyframe=1)
    s.send(today_group=0)
    assert s.pm.propose(QUERY) == [1]


def test_a_session_tied_into_another_older_group_gets_that_group_s_keyframes(scene):
    scene.send(today_group=5)
    assert scene.pm.propose(QUERY) == [20, 21]


def test_an_older_keyframe_s_new_map_pose_and_group_are_followed(scene):
    scene.send(today_group=0)
    moved = dict(OLDER)
    moved[1] = (pose(30.0, 30.0, 100.0), 0)  # the optimiser moved it away
    moved[20] = (pose(49.1, -15.0, 100.0), 0)  # its segment was joined to group 0
    scene.send(today_group=0, older=moved)
    assert scene.pm.propose(QUERY) == [20, 2]
    assert scene.pm.view()["older_keyframes_placed"] == len(OLDER)


def test_the_search_radius_grows_with_the_newest_keyframe_s_covariance_and_the_distance_travelled():
    s = Scene(max_per_keyframe=10)
    far = {7: (pose(50.0, -18.0 + 5.0, 90.0), 0)}  # 5 m from the newest keyframe's own map pose
    s.send(today_group=0, older=far)
    at_newest = TODAY_ODOM[NEWEST]  # travelled 0: radius = base 3 m
    assert s.pm.propose(at_newest) == []
    cov = np.zeros((6, 6))
    cov[0, 0], cov[1, 1] = 0.25, 0.49  # sigma_xy 0.7: 3 + 3 * 0.7 = 5.1 m
    s.send(today_group=0, older=far, newest_cov=cov.ravel())
    assert s.pm.propose(at_newest) == [7]


@pytest.mark.parametrize("drift, found", [(0.05, True), (0.0, False)])
def test_the_search_radius_grows_with_the_odometry_distance_from_the_newest_keyframe(drift, found):
    s = Scene(max_per_keyframe=10, drift_per_m=drift)
    # 40 m further along today's odometry x is 40 m further along the map's y: predicted (50, 22)
    ahead = {12: (pose(50.0, 22.0 + 4.9, 90.0), 0)}  # 4.9 m from there; 3 m + 0.05 * 40 m = 5 m
    s.send(today_group=0, older=ahead)
    query = compose(TODAY_ODOM[NEWEST], pose(40.0, 0.0))
    assert s.pm.propose(query) == ([12] if found else [])


def test_yaw_uncertainty_of_the_newest_keyframe_widens_the_heading_filter():
    s = Scene(max_per_keyframe=10)
    turned = {9: (pose(49.0, -15.0, 140.0), 0)}  # 40 deg off the query's 100 deg
    s.send(today_group=0, older=turned)
    assert s.pm.propose(QUERY) == []
    cov = np.zeros((6, 6))
    cov[5, 5] = math.radians(4.0) ** 2  # 30 + 3 * 4 = 42 deg
    s.send(today_group=0, older=turned, newest_cov=cov.ravel())
    assert s.pm.propose(QUERY) == [9]


def test_keyframes_until_tie_in_retraction_and_re_tie(scene):
    scene.send(today_group=1)
    for _ in range(3):
        assert scene.pm.propose(QUERY) == []
    scene.send(today_group=0)
    v = scene.pm.view()
    assert v["tied_in"] and v["tie_ins"] == 1 and v["keyframes_until_tie_in"] == 3
    assert scene.pm.propose(QUERY) == [1, 2]
    assert scene.log.lines[0][0] == "info" and f"keyframe {NEWEST}" in scene.log.lines[0][1]
    scene.send(today_group=0)  # still tied: no second tie-in
    assert scene.pm.view()["tie_ins"] == 1
    # the backend split today's segment off again: group 1 holds no older keyframe
    scene.send(today_group=1)
    v = scene.pm.view()
    assert v["tied_in"] is False and v["tie_retractions"] == 1
    assert [k for k, _ in scene.log.lines] == ["info", "warning"]
    assert scene.pm.propose(QUERY) == []
    scene.send(today_group=1)
    assert scene.pm.view()["tie_retractions"] == 1  # counted once per retraction
    scene.send(today_group=0)
    v = scene.pm.view()
    assert v["tied_in"] and v["tie_ins"] == 2 and v["tie_retractions"] == 1
    assert v["keyframes_until_tie_in"] == 3  # the first tie-in's, kept
    assert v["session_keyframes"] == 5
    assert scene.pm.propose(QUERY) == [1, 2]
    assert scene.drops == []


def test_a_group_number_of_today_s_only_does_not_tie_even_if_an_older_group_was_numbered_so_before(scene):
    # group 3 held older keyframes in an earlier message; in this one it holds only today's
    older = {k: (p, 3 if g == 0 else g) for k, (p, g) in OLDER.items()}
    scene.send(today_group=1, older=older)
    scene.send(today_group=3, older=OLDER)  # now the older ones are group 0 again
    assert scene.pm.view()["tied_in"] is False
    assert scene.pm.propose(QUERY) == []


def test_the_newest_placed_keyframe_with_odometry_anchors_the_correction(scene):
    # the newest (105) has no odometry pose in this node: 104 is the anchor, same T_map_odom
    del scene.odom[NEWEST]
    scene.send(today_group=0)
    assert scene.pm.view()["tied_in"] is True
    assert scene.pm.propose(QUERY) == [1, 2]
    # no today keyframe with odometry: nothing to tie with
    s = Scene()
    s.odom.clear()
    s.send(today_group=0)
    assert s.pm.view()["tied_in"] is False and s.pm.view()["older_keyframes_placed"] == len(OLDER)


@pytest.mark.parametrize("which", ["poses", "groups", "held"])
def test_arrays_of_different_lengths_refuse_the_whole_message(scene, which):
    scene.send(today_group=0)
    before = scene.pm.view()
    msg = Scene().message(today_group=1, older={**OLDER, 1: (pose(30.0, 30.0), 0)})
    i = {"poses": 1, "groups": 2, "held": 5}[which]
    msg[i] = msg[i][:-1]
    assert scene.update(*msg) == 0
    assert scene.reasons() == ["map_poses_malformed"]
    assert scene.pm.view() == before  # still tied, nothing moved
    assert scene.pm.propose(QUERY) == [1, 2]


def test_map_poses_of_keyframes_the_node_does_not_hold_are_skipped(scene):
    older = {**OLDER, 10: (pose(49.0, -15.05, 100.0), 0), 11: (pose(49.0, -14.95, 100.0), 0)}
    ids, poses, groups, newest, cov, held = scene.message(today_group=0, older=older)
    held[list(ids).index(10)] = False
    held[list(ids).index(11)] = False
    assert scene.update(ids, poses, groups, newest, cov, held) == len(ids) - 2
    assert scene.reasons() == ["map_pose_unknown_keyframe"]
    assert "2 map poses" in scene.drops[0][1]
    assert scene.pm.view()["older_keyframes_placed"] == len(OLDER)
    assert scene.pm.propose(QUERY) == [1, 2]  # 10 and 11 would be nearest


def test_a_newest_keyframe_the_node_does_not_hold_cannot_tie(scene):
    ids, poses, groups, newest, cov, held = scene.message(today_group=0)
    held[ids >= FIRST] = False
    scene.update(ids, poses, groups, newest, cov, held)
    assert scene.reasons() == ["map_pose_unknown_keyframe"]
    assert scene.pm.view()["tied_in"] is False


@pytest.mark.parametrize("bad", ["nan_position", "inf_quaternion", "long_quaternion", "zero_quaternion"])
def test_invalid_map_poses_are_skipped(scene, bad):
    older = {**OLDER, 10: (pose(49.0, -15.05, 100.0), 0)}
    ids, poses, groups, newest, cov, held = scene.message(today_group=0, older=older)
    i = list(ids).index(10)
    if bad == "nan_position":
        poses[i, 0] = np.nan
    elif bad == "inf_quaternion":
        poses[i, 6] = np.inf
    elif bad == "long_quaternion":
        poses[i, 3:] *= 1.05  # 5 % off unit norm
    else:
        poses[i, 3:] = 0.0
    assert scene.update(ids, poses, groups, newest, cov, held) == len(ids) - 1
    assert scene.reasons() == ["map_pose_invalid"]
    assert scene.pm.view()["older_keyframes_placed"] == len(OLDER)
    assert scene.pm.propose(QUERY) == [1, 2]


def test_a_slightly_denormalised_quaternion_is_taken(scene):
    older = {**OLDER, 10: (pose(49.0, -15.05, 100.0), 0)}
    ids, poses, groups, newest, cov, held = scene.message(today_group=0, older=older)
    poses[list(ids).index(10), 3:] *= 1.005
    assert scene.update(ids, poses, groups, newest, cov, held) == len(ids)
    assert scene.drops == []
    assert scene.pm.propose(QUERY) == [10, 1]


def test_an_invalid_newest_pose_falls_back_to_the_next_newest(scene):
    ids, poses, groups, newest, cov, held = scene.message(today_group=0)
    poses[list(ids).index(NEWEST), 3:] = np.nan
    scene.update(ids, poses, groups, newest, cov, held)
    assert scene.reasons() == ["map_pose_invalid"]
    assert scene.pm.view()["tied_in"] is True
    assert scene.pm.propose(QUERY) == [1, 2]


def _bad_covariances():
    nan = np.zeros((6, 6))
    nan[0, 0] = np.nan
    asym = np.diag([0.01] * 6)
    asym[0, 1] = 0.005
    indefinite = np.diag([0.01] * 6)
    indefinite[0, 1] = indefinite[1, 0] = 0.05
    return {"nan": nan.ravel(), "asymmetric": asym.ravel(), "indefinite": indefinite.ravel(), "short": np.zeros(35)}


@pytest.mark.parametrize("which", list(_bad_covariances()))
def test_a_bad_newest_covariance_searches_the_max_radius(which):
    s = Scene(max_per_keyframe=10)
    ring = {7: (pose(50.0, -18.0 + 6.0, 90.0), 0),  # 6 m from the newest: beyond 3 m, within 10 m
            8: (pose(50.0, -18.0 + 11.0, 90.0), 0)}  # 11 m: beyond the cap
    at_newest = TODAY_ODOM[NEWEST]
    s.send(today_group=0, older=ring)  # zero covariance: the base radius
    assert s.pm.propose(at_newest) == []
    s.send(today_group=0, older=ring, newest_cov=_bad_covariances()[which])
    assert s.reasons() == ["map_pose_bad_covariance"]
    assert s.pm.view()["tied_in"] is True
    assert s.pm.propose(at_newest) == [7]
    s.send(today_group=0, older=ring)  # a good covariance again: back to the base radius
    assert s.pm.propose(at_newest) == []


def test_the_covariance_is_the_newest_id_s_and_is_not_used_when_another_keyframe_anchors():
    s = Scene(max_per_keyframe=10)
    del s.odom[NEWEST]  # 104 anchors; newest_covariance describes 105
    ring = {7: (pose(50.0, -19.0 + 6.0, 90.0), 0)}  # 6 m from 104's map pose (50, -19)
    s.send(today_group=0, older=ring, newest_cov=_bad_covariances()["nan"])
    assert s.drops == []
    assert s.pm.propose(TODAY_ODOM[NEWEST - 1]) == []  # the base radius, not the fallback's 10 m


def test_reset_forgets_everything(scene):
    scene.send(today_group=1)
    scene.pm.propose(QUERY)
    scene.send(today_group=0)
    assert scene.pm.propose(QUERY) == [1, 2]
    scene.pm.reset(200)  # a state load: ids are numbered anew
    assert scene.pm.session_first_id == 200
    assert scene.pm.view() == {"tied_in": False, "keyframes_until_tie_in": -1, "tie_ins": 0, "tie_retractions": 0,
                               "proposals": 0, "hypotheses": 0, "hypothesis_proposals": 0,
                               "older_keyframes_placed": 0, "session_keyframes": 0}
    assert scene.pm.propose(QUERY) == []
    # today's keyframes 100..105 are older ones now: placed, and nothing of today's to tie with
    scene.send(today_group=0)
    v = scene.pm.view()
    assert v["older_keyframes_placed"] == len(OLDER) + len(TODAY_ODOM) and v["tied_in"] is False


# ---------------------------------------------------------------- a hypothesis before the tie-in
def loop_to(match_id: int, query_odom) -> np.ndarray:
    """T_match_query of a true loop from today's keyframe at ``query_odom`` to older keyframe ``match_id``."""
    T_map_query = pose_to_matrix(T_MAP_ODOM) @ pose_to_matrix(query_odom)
    return np.linalg.inv(pose_to_matrix(OLDER[match_id][0])) @ T_map_query


def test_one_verified_loop_before_the_tie_in_proposes_near_where_it_puts_today():
    s = Scene(max_per_keyframe=10, hypothesis_keyframes=3)
    s.send(today_group=1)  # older keyframes placed, today not tied
    assert s.pm.propose(QUERY) == []  # no hypothesis yet
    q0 = TODAY_ODOM[NEWEST]
    assert s.pm.hypothesise(2, q0, loop_to(2, q0)) is True
    # the loop's T_map_odom is the true one: the tied-in proposals, nearest first, the group's only
    assert s.pm.propose(QUERY) == [1, 2, 3]
    assert s.pm.propose(QUERY, exclude=[1]) == [2, 3]
    assert s.pm.propose(QUERY) == [1, 2, 3]
    assert s.pm.propose(QUERY) == []  # hypothesis_keyframes used up
    v = s.pm.view()
    assert v["tied_in"] is False and v["hypotheses"] == 1 and v["hypothesis_proposals"] == 8 == v["proposals"]
    assert s.drops == []


def test_a_hypothesis_is_anchored_in_its_match_s_group():
    s = Scene(max_per_keyframe=10, hypothesis_keyframes=5)
    s.send(today_group=1)
    q0 = TODAY_ODOM[NEWEST]
    s.pm.hypothesise(20, q0, loop_to(2, q0))  # a loop to group 5's keyframe 20, placing today as keyframe 2 does
    assert s.pm.propose(QUERY) == [20, 21]  # group 5's keyframes near the prediction, not group 0's


def test_a_wrong_hypothesis_proposes_elsewhere_and_the_newest_comes_first():
    s = Scene(max_per_keyframe=2, hypothesis_keyframes=5)
    s.send(today_group=1)
    q0 = TODAY_ODOM[NEWEST]
    wrong = pose_to_matrix(pose(9.0, 0.0)) @ loop_to(8, q0)  # puts today 9 m past keyframe 8: near nothing
    assert s.pm.hypothesise(8, q0, wrong)
    assert s.pm.propose(QUERY) == []
    assert s.pm.hypothesise(2, q0, loop_to(2, q0))
    assert s.pm.propose(QUERY) == [1, 2]  # at most max_per_keyframe over all hypotheses


def test_a_monocular_loop_puts_the_query_at_its_match():
    s = Scene(max_per_keyframe=10, hypothesis_keyframes=5)
    s.send(today_group=1)
    q0 = TODAY_ODOM[NEWEST]
    unit = loop_to(2, q0)
    unit[:3, 3] /= np.linalg.norm(unit[:3, 3])  # a direction only: a metric reading would put today 1 m off
    assert s.pm.hypothesise(2, q0, unit, metric=False)
    # the query keyframe itself is put at keyframe 2 (its true place is 1.5 m away): 2 comes first
    assert s.pm.propose(q0) == [2, 1, 3]


def test_no_hypothesis_once_tied_in_off_or_without_a_placed_match():
    s = Scene(max_per_keyframe=10, hypothesis_keyframes=5)
    q0 = TODAY_ODOM[NEWEST]
    assert s.pm.hypothesise(2, q0, loop_to(2, q0)) is False  # keyframe 2 not placed yet
    s.send(today_group=0)  # tied in
    assert s.pm.hypothesise(2, q0, loop_to(2, q0)) is False
    assert s.pm.view()["hypotheses"] == 0
    off = Scene(max_per_keyframe=10, hypothesis_keyframes=0)
    off.send(today_group=1)
    assert off.pm.hypothesise(2, q0, loop_to(2, q0)) is False
    assert off.pm.propose(QUERY) == []


def test_the_tie_in_replaces_the_hypotheses():
    s = Scene(max_per_keyframe=10, hypothesis_keyframes=50)
    s.send(today_group=1)
    q0 = TODAY_ODOM[NEWEST]
    wrong = pose_to_matrix(pose(0.0, 30.0)) @ loop_to(2, q0)
    assert s.pm.hypothesise(2, q0, wrong)
    s.send(today_group=0)  # the backend ties today in (its own T_map_odom)
    s.send(today_group=1)  # ... and splits it off again: the wrong hypothesis does not come back
    assert s.pm.view()["tie_retractions"] == 1
    assert s.pm.propose(QUERY) == []


@pytest.mark.parametrize("query, rel", [
    (None, "good"), (TODAY_ODOM[NEWEST], None), (TODAY_ODOM[NEWEST], "nan"),
    (TODAY_ODOM[NEWEST], "shape"), (TODAY_ODOM[NEWEST], "scaled"), (np.array([0, 0, 0, 0, 0, 0, 0.0]), "good"),
])
def test_a_loop_without_a_usable_pose_is_counted_and_makes_no_hypothesis(query, rel):
    s = Scene(max_per_keyframe=10, hypothesis_keyframes=5)
    s.send(today_group=1)
    T = loop_to(2, TODAY_ODOM[NEWEST])
    T = {"good": T, None: None, "nan": np.full((4, 4), np.nan), "shape": T[:3], "scaled": 2.0 * T}[rel]
    assert s.pm.hypothesise(2, query, T) is False
    assert s.reasons() == ["hypothesis_bad_pose"]
    assert s.pm.propose(QUERY) == [] and s.pm.view()["hypotheses"] == 0


def test_hypotheses_are_bounded():
    from airloop_ros.pipeline.proximity import MAX_HYPOTHESES

    s = Scene(max_per_keyframe=10, hypothesis_keyframes=50)
    s.send(today_group=1)
    q0 = TODAY_ODOM[NEWEST]
    assert s.pm.hypothesise(2, q0, loop_to(2, q0))  # the true one, oldest
    for k in range(MAX_HYPOTHESES):
        s.pm.hypothesise(8, q0, pose_to_matrix(pose(0.0, 40.0 + 5 * k)) @ loop_to(8, q0))
    assert s.pm.view()["hypotheses"] == MAX_HYPOTHESES + 1
    assert s.pm.propose(QUERY) == []  # the true one fell out


def test_a_hypothesis_follows_its_match_when_the_backend_renumbers_the_groups():
    s = Scene(max_per_keyframe=10, hypothesis_keyframes=5)
    s.send(today_group=1)
    q0 = TODAY_ODOM[NEWEST]
    assert s.pm.hypothesise(2, q0, loop_to(2, q0))
    # the next message labels the older segments anew: group 0 is now 7, group 5 is now 0
    s.send(today_group=1, older={k: (p, {0: 7, 5: 0}[g]) for k, (p, g) in OLDER.items()})
    assert s.pm.propose(QUERY) == [1, 2, 3]  # keyframe 2's group, whatever its label
