"""metrics.recall_at_100p: the per-query and global forms, ties, exclusion, a row-by-row reference loop."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.metrics import (
    exclusion_mask,
    recall_at_100p_global,
    recall_at_100p_per_query,
)

T, F = True, False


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
