"""metrics.exclusion_mask: frame windows, stamp windows, the diagonal, bad arguments."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.metrics import (
    exclusion_mask,
)

T, F = True, False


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
