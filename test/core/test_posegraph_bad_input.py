"""Bad input to the pose graph: each refused or handled with a counted reason, the graph intact."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.posegraph import REASONS, PoseGraph, Rejected

I7 = np.array([0.0, 0, 0, 0, 0, 0, 1])


def _pose(x, y=0.0):
    return np.array([x, y, 0, 0, 0, 0, 1.0])


def _cov(s=0.01):
    return np.eye(6) * s


def _odom_cov(i):
    """A consistent accumulated odometry covariance: position grows, rotation stays tiny."""
    return np.diag([0.001 * (i + 1)] * 3 + [1e-7 * (i + 1)] * 3)


def _graph(n=5):
    g = PoseGraph(robust_kernel="none")
    for i in range(n):
        g.add_keyframe(i, float(i), _pose(i), _odom_cov(i))
    return g


def _snapshot(g):
    ids, st, poses = g.trajectory()
    return ids.copy(), st.copy(), poses.copy(), len(g.edges())


def _unchanged(g, snap):
    ids, st, poses, n = snap
    i2, s2, p2, n2 = _snapshot(g)
    np.testing.assert_array_equal(i2, ids)
    np.testing.assert_array_equal(s2, st)
    np.testing.assert_allclose(p2, poses, atol=1e-9)
    assert n2 == n


@pytest.mark.parametrize("call, reason", [
    (lambda g: g.add_keyframe(9, 9.0, [np.nan, 0, 0, 0, 0, 0, 1]), "keyframe_bad_pose"),
    (lambda g: g.add_keyframe(9, 9.0, [1, 0, 0, 0, 0, 0, 0]), "keyframe_bad_pose"),
    (lambda g: g.add_keyframe(9, float("nan"), _pose(9)), "keyframe_bad_stamp"),
    (lambda g: g.add_keyframe(2, 9.0, _pose(9)), "keyframe_duplicate"),
    (lambda g: g.add_keyframe(9, 3.5, _pose(9)), "keyframe_out_of_order"),
    (lambda g: g.add_keyframe(9, 4.0, _pose(9)), "keyframe_out_of_order"),  # same stamp as the newest
    (lambda g: g.add_loop(4, 7, I7, _cov()), None),  # pending: not a rejection (tested below)
    (lambda g: g.add_loop(4, 4, I7, _cov()), "loop_self"),
    (lambda g: g.add_loop(4, 1, [0, 0, np.inf, 0, 0, 0, 1], _cov()), "loop_bad_pose"),
    (lambda g: g.add_loop(4, 1, I7, np.zeros(36)), "loop_bad_covariance"),
    (lambda g: g.add_loop(4, 1, I7, -_cov()), "loop_bad_covariance"),
    (lambda g: g.add_loop(4, 1, I7, np.full(36, np.nan)), "loop_bad_covariance"),
    (lambda g: g.add_loop(4, 1, I7, _cov(), query_stamp=4.5), "loop_stamp_mismatch"),
    (lambda g: g.add_loop(4, 1, I7, _cov(), match_stamp=float("nan")), "loop_stamp_mismatch"),
    # quaternions far from unit norm: a broken sender, refused as the node refuses them
    (lambda g: g.add_keyframe(9, 9.0, [9, 0, 0, 0, 0, 0, 100.0]), "keyframe_bad_pose"),
    (lambda g: g.add_keyframe(9, 9.0, [9, 0, 0, 0, 0, 0, 1e-6]), "keyframe_bad_pose"),
    (lambda g: g.add_loop(4, 1, [3, 0, 0, 0, 0, 0, 100.0], _cov()), "loop_bad_pose"),
    (lambda g: g.add_loop(4, 1, [3, 0, 0, 0, 0, 0, 1e-6], _cov()), "loop_bad_pose"),
    # a translation no map has: the gate's arithmetic would overflow to NaN, which never exceeds a gate
    (lambda g: g.add_loop(4, 1, [1e300, 0, 0, 0, 0, 0, 1], _cov()), "loop_bad_pose"),
])
def test_each_bad_input_is_refused_with_its_reason_and_leaves_the_graph_intact(call, reason):
    g = _graph()
    snap = _snapshot(g)
    if reason is None:
        assert call(g) == "pending"
        _unchanged(g, snap)
        return
    assert reason in REASONS
    with pytest.raises(Rejected) as e:
        call(g)
    assert e.value.reason == reason
    assert g.counts == {reason: 1}
    _unchanged(g, snap)
    # Still usable: the next good keyframe and loop go in.
    g.add_keyframe(5, 5.0, _pose(5), _odom_cov(5))
    assert g.add_loop(5, 0, _pose(5), _cov(1e-4)) == "added"
    assert np.all(np.isfinite(g.trajectory()[2]))


def test_unknown_keyframes_in_loops():
    g = PoseGraph()
    g.add_keyframe(0, 0.0, _pose(0))
    g.add_keyframe(2, 2.0, _pose(2))  # keyframe 1 never arrives (e.g. it was refused upstream)
    with pytest.raises(Rejected) as e:
        g.add_loop(2, 1, I7, _cov())
    assert e.value.reason == "loop_unknown_keyframe"


def test_a_loop_waits_for_its_query_keyframe_then_joins_or_expires():
    g = _graph(3)
    assert g.add_loop(3, 0, _pose(3), _cov(1e-4)) == "pending"
    assert g.add_loop(4, 0, _pose(4), _cov(1e-4)) == "pending"
    assert g.n_pending == 2 and g.n_loops == 0
    g.add_keyframe(3, 3.0, _pose(3))
    assert g.n_loops == 1 and g.n_pending == 1
    g.add_keyframe(5, 5.0, _pose(5))  # 4 was skipped: its loop can never join
    assert g.n_pending == 0 and g.counts["loop_pending_expired"] == 1


def test_pending_loops_are_bounded():
    g = PoseGraph(max_pending=2)
    g.add_keyframe(0, 0.0, _pose(0))
    for q in (5, 6, 7):
        assert g.add_loop(q, 0, I7, _cov()) == "pending"
    assert g.n_pending == 2 and g.counts["loop_pending_overflow"] == 1


def test_duplicate_loops_in_either_direction_are_refused():
    g = _graph()
    g.add_loop(4, 1, _pose(3), _cov(1e-3))
    for q, m in ((4, 1), (1, 4)):
        with pytest.raises(Rejected) as e:
            g.add_loop(q, m, _pose(3), _cov(1e-3))
        assert e.value.reason == "loop_duplicate"
    assert g.n_loops == 1 and g.counts["loop_duplicate"] == 2


def test_bad_or_shrinking_odometry_covariance_falls_back_to_the_model():
    g = PoseGraph()
    g.add_keyframe(0, 0.0, _pose(0), _odom_cov(0))
    g.add_keyframe(1, 1.0, _pose(1), np.full(36, np.nan))
    assert g.counts["keyframe_bad_covariance"] == 1
    g.add_keyframe(2, 2.0, _pose(2), _odom_cov(2))
    g.add_keyframe(3, 3.0, _pose(3), _odom_cov(0))  # shrank: not an odometry covariance
    assert g.counts["odometry_covariance_inconsistent"] == 1
    model = g.odometry_noise.covariance(1.0, 0.0)
    odom_edges = [e for e in g.edges() if e[0] == "odom"]
    np.testing.assert_allclose(odom_edges[0][4], model)
    np.testing.assert_allclose(odom_edges[2][4], model)
    # From 1 (no covariance) to 2: the model as well; from a growing pair: the growth.
    g.add_keyframe(4, 4.0, _pose(4), _odom_cov(2))
    grown = [e for e in g.edges() if e[0] == "odom"][-1][4]
    # growth of x: 0.003 - 0.001 - (1 m lever arm)^2 * 0 (rot_x/y do not move x along x) ...
    # and of y: 0.003 - 0.001 - 1^2 * 1e-7 (yaw variance at 3 swings y by the 1 m step)
    assert grown[0, 0] == pytest.approx(0.002, rel=1e-6)
    assert grown[1, 1] == pytest.approx(0.002 - 1e-7, rel=1e-6)


def test_odometry_gap_inflates_the_edge_and_a_jump_starts_a_segment():
    g = PoseGraph()
    g.add_keyframe(0, 0.0, _pose(0))
    g.add_keyframe(1, 1.0, _pose(1), gap=True)
    edge = [e for e in g.edges() if e[0] == "odom"][-1][4]
    np.testing.assert_allclose(edge, g.gap_inflation * g.odometry_noise.covariance(1.0, 0.0))
    assert g.counts["odometry_gap"] == 1
    g.add_keyframe(2, 2.0, _pose(500))  # 499 m in 1 s
    assert g.counts["odometry_jump"] == 1 and g.n_segments == 2
    assert np.all(np.isfinite(g.trajectory()[2]))


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="robust_kernel"):
        PoseGraph(robust_kernel="tukey-ish")
    with pytest.raises(ValueError, match="robust_param"):
        PoseGraph(robust_param=0)
    with pytest.raises(ValueError, match="reset_sigmas"):
        PoseGraph(reset_sigmas=(0, 1))
    with pytest.raises(ValueError, match="hold_sigma_m"):
        PoseGraph(hold_sigma_m=float("nan"))
    with pytest.raises(ValueError, match="hold_keyframes"):
        PoseGraph(hold_keyframes=0)


def test_a_loop_whose_residual_is_not_finite_fails_the_gate():
    g = PoseGraph(robust_kernel="none", max_loop_translation_m=float("inf"))
    for i in range(5):
        g.add_keyframe(i, float(i), _pose(i), _odom_cov(i))
    snap = _snapshot(g)
    with pytest.raises(Rejected) as e:
        g.add_loop(4, 1, [1e300, 0, 0, 0, 0, 0, 1], _cov())
    assert e.value.reason == "loop_inconsistent"
    _unchanged(g, snap)


@pytest.mark.parametrize("bad", [dict(stamp=2.0**31 - 1), dict(kid=2**63), dict(kid=2**63, stamp=2.0**31 - 1)])
def test_one_keyframe_far_ahead_does_not_lock_out_the_ones_after_it(bad):
    g = _graph()
    kid, stamp = bad.get("kid", 5), bad.get("stamp", 5.0)
    assert g.add_keyframe(kid, stamp, _pose(5), _odom_cov(5)) is None   # held, not in the graph
    assert len(g) == 5 and g.counts["keyframe_jump_held"] == 1
    for i in range(5, 25):   # the next 20 legitimate keyframes all go in
        assert g.add_keyframe(i + 1 if kid == 5 else i, float(i) + 0.5, _pose(i), _odom_cov(i)) is not None
    assert len(g) == 25
    assert g.counts["keyframe_jump_refused"] == 1 and "keyframe_out_of_order" not in g.counts
    assert kid not in set(g.trajectory()[0].tolist())


def test_a_real_jump_ahead_is_confirmed_by_the_next_keyframe():
    """A robot parked overnight inside one run: the first keyframe after the pause is held, the
    next one (following it closely) confirms it, and both go in, in order."""
    g = _graph()
    day = 86400.0
    assert g.add_keyframe(5, 4.0 + day, _pose(5), _odom_cov(5)) is None
    assert g.add_keyframe(6, 5.0 + day, _pose(6), _odom_cov(6)) is not None
    ids, stamps, _ = g.trajectory()
    assert ids.tolist() == [0, 1, 2, 3, 4, 5, 6] and stamps[-2] == 4.0 + day
    assert g.counts["keyframe_jump_confirmed"] == 1 and "keyframe_jump_refused" not in g.counts


def test_a_loop_to_a_held_keyframe_waits_and_joins_once_it_is_confirmed():
    g = _graph()
    assert g.add_keyframe(5, 5000.0, _pose(5), _odom_cov(5)) is None
    assert g.add_loop(5, 0, _pose(5), _cov(1e-4)) == "pending"
    g.add_keyframe(6, 5001.0, _pose(6), _odom_cov(6))
    assert g.n_loops == 1 and g.n_pending == 0


class _FooledPairCheck(PoseGraph):
    """A pose graph whose pairwise check vouches for any two loops: the case where a voucher that
    looked consistent with a held loop fails the gate once the held loop is in."""

    def _pair_consistent(self, a, b):
        return True


def _two_segments(g):
    for i in range(10):
        g.add_keyframe(i, float(i), _pose(i))
    for i in range(10, 20):   # odometry reset: a second segment, 100 m off, that only loops can tie
        g.add_keyframe(i, float(i), _pose(i + 100.0), reset=(i == 10))


def test_a_held_loop_vouched_for_by_a_loop_the_gate_then_rejects_is_taken_out_again():
    clean, g = PoseGraph(), _FooledPairCheck()
    _two_segments(clean)
    _two_segments(g)
    assert g.n_segments == 2
    # wrong: keyframe 12 is really 2 m from keyframe 2 (segment 2 placed as if it were 8 m off)
    assert g.add_loop(12, 2, _pose(8.0), _cov(1e-4)) == "held"
    # the "voucher" disagrees with it by 30 m: once the wrong loop is in, the gate refuses it
    with pytest.raises(Rejected) as e:
        g.add_loop(15, 5, _pose(40.0), _cov(1e-4))
    assert e.value.reason == "loop_inconsistent"
    assert g.counts["loop_held_voucher_rejected"] == 1
    assert g.n_loops == 0 and g.n_held == 1 and g.n_segments == 2
    assert not [k for k, *_ in g.edges() if k == "loop"]
    # the map is the graph that never saw either loop
    diff = np.abs(g.trajectory()[2][:, :3] - clean.trajectory()[2][:, :3]).max()
    assert diff < 0.01, diff
