"""The retrieval metrics' shared input checks: every bad input named, no positive at all."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.metrics import (
    pr_curve,
    recall_at_100p_global,
    recall_at_100p_per_query,
    recall_at_n,
)

T, F = True, False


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
