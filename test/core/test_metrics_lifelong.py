"""AP / BWT / FWT per paper eq. 14 on hand-worked matrices."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.metrics import lifelong_summary

# R[i, j]: performance on environment j after learning environment i.
R3 = np.array(
    [
        [0.50, 0.20, 0.10],
        [0.40, 0.60, 0.30],
        [0.45, 0.50, 0.70],
    ]
)


def test_hand_worked_3x3():
    # AP  = (0.50 + 0.40 + 0.60 + 0.45 + 0.50 + 0.70) / 6 = 3.15 / 6 = 0.525
    # BWT = ((0.40-0.50) + (0.45-0.50) + (0.50-0.60)) / 3 = -0.25 / 3
    # FWT = (0.20 + 0.10 + 0.30) / 3 = 0.2
    out = lifelong_summary(R3)
    assert out["ap"] == pytest.approx(0.525)
    assert out["bwt"] == pytest.approx(-0.25 / 3)
    assert out["fwt"] == pytest.approx(0.2)
    assert all(type(v) is float for v in out.values())


def test_no_forgetting_gives_zero_bwt_and_lists_accepted():
    # every column constant from its diagonal on -> BWT exactly 0
    r = [[0.3, 0.1], [0.3, 0.8]]
    out = lifelong_summary(r)
    assert out["bwt"] == 0.0
    # AP = (0.3 + 0.3 + 0.8) / 3; FWT = 0.1 / 1
    assert out["ap"] == pytest.approx(1.4 / 3)
    assert out["fwt"] == pytest.approx(0.1)


def test_single_environment():
    out = lifelong_summary([[0.8]])
    assert out == {"ap": pytest.approx(0.8), "bwt": None, "fwt": None}


def test_na_cells():
    r = R3.copy()
    r[0, 2] = np.nan  # upper triangle: only FWT uses it
    with pytest.raises(ValueError, match=r"\(0, 2\)"):
        lifelong_summary(r)
    out = lifelong_summary(r, na="none")
    assert out["fwt"] is None
    assert out["ap"] == pytest.approx(0.525) and out["bwt"] == pytest.approx(-0.25 / 3)
    r = R3.copy()
    r[1, 1] = np.nan  # diagonal R_22: AP and BWT (R_32 - R_22) use it, FWT does not
    out = lifelong_summary(r, na="none")
    assert out["ap"] is None and out["bwt"] is None and out["fwt"] == pytest.approx(0.2)
    r = R3.copy()
    r[2, 2] = np.nan  # R_TT: in AP only (BWT never subtracts the last diagonal)
    out = lifelong_summary(r, na="none")
    assert out["ap"] is None
    assert out["bwt"] == pytest.approx(-0.25 / 3) and out["fwt"] == pytest.approx(0.2)
    assert not any(isinstance(v, float) and math.isnan(v) for v in out.values())


def test_bad_inputs():
    with pytest.raises(ValueError, match="square"):
        lifelong_summary(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="square"):
        lifelong_summary(np.zeros((0, 0)))
    with pytest.raises(ValueError, match="square"):
        lifelong_summary([0.1, 0.2])
    with pytest.raises(ValueError, match="infinite"):
        lifelong_summary([[0.1, np.inf], [0.2, 0.3]])
    with pytest.raises(TypeError, match="numeric"):
        lifelong_summary([["a", "b"], ["c", "d"]])
    with pytest.raises(ValueError, match="na must be"):
        lifelong_summary(R3, na="ignore")
