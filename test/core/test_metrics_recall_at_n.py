"""metrics.recall_at_n on hand-worked rankings."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.metrics import (
    recall_at_n,
)

T, F = True, False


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
