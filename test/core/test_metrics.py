"""Retrieval metrics: both R@100P forms, PR curve with ties, recall@N, exclusion."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.metrics import (
    exclusion_mask,
    pr_curve,
    recall_at_100p_global,
    recall_at_100p_per_query,
    recall_at_n,
)

T, F = True, False


# ---------------------------------------------------------------- R@100P forms
def test_per_query_higher_than_global():
    # row 0: pos 0.9 beats its best negative 0.8            -> r0 = 1/1
    # row 1: best negative 0.7 beats both positives 0.6, 0.2 -> r1 = 0/2
    # per-query = (1 + 0) / 2 = 0.5
    # global: best negative overall 0.8; positives above it: {0.9} -> 1/3
    sim = np.array([[0.9, 0.8, 0.3], [0.7, 0.6, 0.2]])
    gt = np.array([[T, F, F], [F, T, T]])
    assert recall_at_100p_per_query(sim, gt) == pytest.approx(0.5)
    assert recall_at_100p_global(sim, gt) == pytest.approx(1 / 3)


def _global_higher_case():
    # row 0: 3 positives (0.9, 0.8, 0.7) all above its negative 0.1 -> r0 = 3/3
    # row 1: its positive 0.3 is below its negative 0.4             -> r1 = 0/1
    # row 2: no positive, negatives all 0.5                         -> r2 = 0 (reference) or skipped
    sim = np.array(
        [
            [0.9, 0.8, 0.7, 0.1],
            [0.3, 0.4, 0.0, 0.0],
            [0.5, 0.5, 0.5, 0.5],
        ]
    )
    gt = np.array([[T, T, T, F], [T, F, F, F], [F, F, F, F]])
    return sim, gt


def test_global_higher_than_per_query_and_empty_rows():
    sim, gt = _global_higher_case()
    # per-query (zero): (1 + 0 + 0) / 3 ; (skip): (1 + 0) / 2
    assert recall_at_100p_per_query(sim, gt) == pytest.approx(1 / 3)
    assert recall_at_100p_per_query(sim, gt, empty_rows="zero") == pytest.approx(1 / 3)
    assert recall_at_100p_per_query(sim, gt, empty_rows="skip") == pytest.approx(0.5)
    # global: best negative 0.5 (row 2); positives above: 0.9, 0.8, 0.7 of 4 -> 0.75
    assert recall_at_100p_global(sim, gt) == pytest.approx(0.75)


def test_ties_are_pessimistic_in_both_forms():
    # One row; the positive at 0.8 is tied with a negative at 0.8 and sits
    # BEFORE it, so a stable sort would (wrongly) count it: leading run 2/3.
    # Grouped ties: only 0.9 is separable -> 1/3 in both forms.
    sim = np.array([[0.9, 0.8, 0.8, 0.5]])
    gt = np.array([[T, T, F, T]])
    assert recall_at_100p_per_query(sim, gt) == pytest.approx(1 / 3)
    assert recall_at_100p_global(sim, gt) == pytest.approx(1 / 3)


def test_top_negative_gives_zero_and_no_negative_gives_one():
    sim = np.array([[0.2, 0.9, 0.1]])
    assert recall_at_100p_global(sim, np.array([[T, F, T]])) == 0.0
    assert recall_at_100p_per_query(sim, np.array([[T, F, T]])) == 0.0
    assert recall_at_100p_global(sim, np.array([[T, T, T]])) == 1.0
    assert recall_at_100p_per_query(sim, np.array([[T, T, T]])) == 1.0


def test_diagonal_exclusion_all_vs_all():
    # 3 frames all-vs-all; the self matches (1.0) are marked positive.
    # Without exclusion: row 0: 1.0(P) 0.7(N) 0.6(P) -> 1/2; row 1: 1.0(P) 0.7(N) 0.2(N) -> 1/1;
    #   row 2: 1.0(P) 0.6(P) 0.2(N) -> 2/2                         per-query = 2.5/3
    # With the diagonal excluded: row 0: 0.7(N) 0.6(P) -> 0/1; row 1: no positive -> 0;
    #   row 2: 0.6(P) 0.2(N) -> 1/1                                per-query = 1/3
    sim = np.array([[1.0, 0.7, 0.6], [0.7, 1.0, 0.2], [0.6, 0.2, 1.0]])
    gt = np.array([[T, F, T], [F, T, F], [T, F, T]])
    assert recall_at_100p_per_query(sim, gt) == pytest.approx(2.5 / 3)
    assert recall_at_100p_per_query(sim, gt, exclude="diagonal") == pytest.approx(1 / 3)
    assert recall_at_100p_per_query(sim, gt, exclude=exclusion_mask(3, diagonal=True)) == pytest.approx(1 / 3)
    # global, diagonal excluded: negatives 0.7, 0.7, 0.2, 0.2; positives 0.6, 0.6 -> 0
    assert recall_at_100p_global(sim, gt, exclude="diagonal") == 0.0


def test_temporal_window_exclusion_changes_result():
    # 4 frames in a row; the neighbour (|i-j| = 1) is a positive with high score,
    # the far positive (|i-j| = 3) scores below a negative.
    sim = np.array(
        [
            [1.0, 0.9, 0.5, 0.3],
            [0.9, 1.0, 0.8, 0.1],
            [0.5, 0.8, 1.0, 0.9],
            [0.3, 0.1, 0.9, 1.0],
        ]
    )
    gt = np.array([[T, T, F, T], [T, T, T, F], [F, T, T, T], [T, F, T, T]])
    # window=1 keeps only |i-j| >= 2: row 0: 0.5(N) 0.3(P) -> 0/1; row 1: 0.1(N) -> no pos;
    # row 2: 0.5(N) -> no pos; row 3: 0.3(P) 0.1(N) -> 1/1. per-query = 1/4, skip = 1/2
    ex = exclusion_mask(4, window=1)
    assert recall_at_100p_per_query(sim, gt, exclude=ex) == pytest.approx(0.25)
    assert recall_at_100p_per_query(sim, gt, exclude=ex, empty_rows="skip") == pytest.approx(0.5)
    # global over kept pairs: negatives 0.5, 0.1, 0.5, 0.1 ; positives 0.3, 0.3 -> 0
    assert recall_at_100p_global(sim, gt, exclude=ex) == 0.0


# ------------------------------------------------------------- exclusion masks
def test_exclusion_mask_by_frames_and_stamps():
    expected = np.array(
        [
            [T, T, F, F],
            [T, T, T, F],
            [F, T, T, T],
            [F, F, T, T],
        ]
    )
    assert np.array_equal(exclusion_mask(4, window=1), expected)
    assert np.array_equal(exclusion_mask(4, window=0), np.eye(4, dtype=bool))
    # stamps 0, 0.5, 2, 2.2 s with a 0.6 s window: pairs (0,1) and (2,3) plus the diagonal
    st = np.array([0.0, 0.5, 2.0, 2.2])
    by_time = exclusion_mask(4, window_s=0.6, query_stamps=st)
    exp_time = np.eye(4, dtype=bool)
    exp_time[0, 1] = exp_time[1, 0] = exp_time[2, 3] = exp_time[3, 2] = True
    assert np.array_equal(by_time, exp_time)
    # queries 10, 11 against a database holding frames 8..12, window 1
    qd = exclusion_mask(2, 5, window=1, query_index=[10, 11], db_index=[8, 9, 10, 11, 12])
    assert np.array_equal(qd, np.array([[F, T, T, T, F], [F, F, T, T, T]]))


def test_exclusion_mask_bad_arguments():
    with pytest.raises(ValueError, match="diagonal"):
        exclusion_mask(2, 3, diagonal=True)
    with pytest.raises(ValueError, match="window"):
        exclusion_mask(3, window=-1)
    with pytest.raises(ValueError, match="query_stamps"):
        exclusion_mask(3, window_s=1.0)
    with pytest.raises(ValueError, match="db_stamps"):
        exclusion_mask(2, 3, window_s=1.0, query_stamps=[0.0, 1.0])
    with pytest.raises(ValueError, match="query_index"):
        exclusion_mask(2, window=1, query_index=[0, 1, 2])


# -------------------------------------------------------------------- PR curve
def test_pr_curve_groups_ties():
    # scores 0.9(P) 0.8(P) 0.8(N) 0.5(P), P = 3; thresholds 0.9, 0.8, 0.5:
    #   >= 0.9: TP 1, N 1 -> p 1,   r 1/3
    #   >= 0.8: TP 2, N 3 -> p 2/3, r 2/3
    #   >= 0.5: TP 3, N 4 -> p 3/4, r 1
    sim = np.array([[0.9, 0.8], [0.8, 0.5]])
    gt = np.array([[T, T], [F, T]])
    precision, recall, thr = pr_curve(sim, gt)
    np.testing.assert_allclose(thr, [0.9, 0.8, 0.5])
    np.testing.assert_allclose(precision, [1.0, 2 / 3, 0.75])
    np.testing.assert_allclose(recall, [1 / 3, 2 / 3, 1.0])


def test_pr_curve_matches_bruteforce_threshold_sweep():
    rng = np.random.default_rng(3)
    sim = np.round(rng.random((12, 15)), 1)  # coarse rounding -> many ties
    gt = rng.random((12, 15)) < 0.3
    precision, recall, thr = pr_curve(sim, gt)
    for p, r, t in zip(precision, recall, thr):
        sel = sim >= t
        assert p == pytest.approx(gt[sel].mean())
        assert r == pytest.approx(gt[sel].sum() / gt.sum())
    assert np.all(np.diff(thr) < 0) and np.all(np.diff(recall) >= 0)
    # global R@100P = recall just before the first negative enters, by sweep:
    exact = [r for p, r in zip(precision, recall) if p == 1.0]
    assert recall_at_100p_global(sim, gt) == pytest.approx(max(exact, default=0.0))


def test_per_query_matches_row_by_row_reference_loop():
    # Independent computation: sort each row, walk the leading run by hand
    # (no ties in continuous random data, so sort order is unambiguous).
    rng = np.random.default_rng(7)
    sim = rng.random((20, 30))
    gt = rng.random((20, 30)) < 0.2
    gt[0] = False  # a row with no positive
    vals = []
    for row_s, row_g in zip(sim, gt):
        order = np.argsort(-row_s)
        run = 0
        for j in order:
            if not row_g[j]:
                break
            run += 1
        vals.append(run / row_g.sum() if row_g.sum() else 0.0)
    assert recall_at_100p_per_query(sim, gt) == pytest.approx(np.mean(vals))


# ------------------------------------------------------------------- recall@N
def test_recall_at_n_hand_worked():
    # row 0: best positive (0.7) ranked 3rd (0.9, 0.8 negatives)  -> hit at N >= 3
    # row 1: best positive (0.95) ranked 1st                      -> hit at all N
    # row 2: no positive                                          -> skipped / miss
    # row 3: positive 0.6 tied with negative 0.6, behind 0.9      -> pessimistic rank 3
    sim = np.array(
        [
            [0.9, 0.8, 0.7, 0.6],
            [0.1, 0.95, 0.2, 0.3],
            [0.5, 0.4, 0.3, 0.2],
            [0.9, 0.6, 0.6, 0.1],
        ]
    )
    gt = np.array([[F, F, T, F], [F, T, F, F], [F, F, F, F], [F, T, F, F]])
    r = recall_at_n(sim, gt, ns=(1, 2, 3, 10))
    assert r == pytest.approx({1: 1 / 3, 2: 1 / 3, 3: 1.0, 10: 1.0})
    rz = recall_at_n(sim, gt, ns=(1, 3), empty_rows="zero")
    assert rz == pytest.approx({1: 1 / 4, 3: 3 / 4})
    assert recall_at_n(sim, gt, ns=2) == pytest.approx({2: 1 / 3})
    # excluding row 0's two top negatives moves its positive to rank 1
    ex = np.zeros_like(gt)
    ex[0, :2] = True
    assert recall_at_n(sim, gt, ns=(1,), exclude=ex)[1] == pytest.approx(2 / 3)


# ------------------------------------------------------------------ bad inputs
@pytest.mark.parametrize(
    "fn", [recall_at_100p_per_query, recall_at_100p_global, pr_curve, lambda s, g, **k: recall_at_n(s, g, **k)]
)
def test_bad_inputs_name_the_problem(fn):
    sim = np.array([[0.9, 0.1], [0.2, 0.8]])
    gt = np.array([[T, F], [F, T]])
    with pytest.raises(ValueError, match="gt shape"):
        fn(sim, gt[:1])
    with pytest.raises(ValueError, match="2-D"):
        fn(sim[0], gt[0])
    bad = sim.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"non-finite.*\(1, 0\)"):
        fn(bad, gt)
    with pytest.raises(ValueError, match="0/1"):
        fn(sim, np.array([[1, -1], [0, 1]]))
    with pytest.raises(ValueError, match="exclude mask shape"):
        fn(sim, gt, exclude=np.zeros((3, 3), dtype=bool))
    with pytest.raises(TypeError, match="exclude mask must be boolean"):
        fn(sim, gt, exclude=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="square"):
        fn(sim[:, :1], gt[:, :1], exclude="diagonal")
    with pytest.raises(ValueError, match="empty"):
        fn(np.zeros((0, 2)), np.zeros((0, 2), dtype=bool))


def test_no_positive_at_all():
    sim = np.array([[0.9, 0.1]])
    gt = np.array([[F, F]])
    with pytest.raises(ValueError, match="no positive"):
        recall_at_100p_global(sim, gt)
    with pytest.raises(ValueError, match="no positive"):
        pr_curve(sim, gt)
    assert recall_at_100p_per_query(sim, gt) == 0.0  # reference: empty rows count 0
    with pytest.raises(ValueError, match="no query row has a positive"):
        recall_at_100p_per_query(sim, gt, empty_rows="skip")
    with pytest.raises(ValueError, match="empty_rows"):
        recall_at_100p_per_query(sim, gt, empty_rows="drop")
    with pytest.raises(ValueError, match="positive integer"):
        recall_at_n(sim, np.array([[T, F]]), ns=(0,))
