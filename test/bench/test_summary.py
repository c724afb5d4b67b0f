"""AP/ACC/BWT/FWT through the benchmark's report code, against hand-worked values."""

import pytest

from airloop_bench.summary import mean_matrix, mean_std, summarize

# Hand example: T = 3.
R = [[0.5, 0.2, 0.1],
     [0.4, 0.6, 0.3],
     [0.3, 0.5, 0.7]]


def test_complete_matrix_hand_values():
    s = summarize(R)
    # AP = (0.5 + 0.4 + 0.6 + 0.3 + 0.5 + 0.7) / 6
    assert s["ap"] == pytest.approx(3.0 / 6)
    # BWT = ((0.4-0.5) + (0.3-0.5) + (0.5-0.6)) / 3
    assert s["bwt"] == pytest.approx(-0.4 / 3)
    # FWT = (0.2 + 0.1 + 0.3) / 3
    assert s["fwt"] == pytest.approx(0.2)
    # ACC = mean of the final row = (0.3 + 0.5 + 0.7) / 3
    assert s["acc"] == pytest.approx(0.5)
    assert s["notes"] == []


def test_single_na_cell_is_excluded_not_zero():
    r = [row[:] for row in R]
    r[2][1] = None
    s = summarize(r)
    assert s["ap"] == pytest.approx((0.5 + 0.4 + 0.6 + 0.3 + 0.7) / 5)
    assert s["bwt"] == pytest.approx((-0.1 - 0.2) / 2)   # the (2,1) term is dropped
    assert s["fwt"] == pytest.approx(0.2)
    assert s["acc"] == pytest.approx((0.3 + 0.7) / 2)
    assert any("(2, 1)" in n for n in s["notes"])


def test_na_in_final_row_left_out_of_acc():
    r = [row[:] for row in R]
    r[2][0] = None
    s = summarize(r)
    assert s["acc"] == pytest.approx((0.5 + 0.7) / 2)   # not (0 + 0.5 + 0.7) / 3
    assert s["ap"] == pytest.approx((0.5 + 0.4 + 0.6 + 0.5 + 0.7) / 5)


def test_na_column_environment_without_positives():
    r = [[v if j != 1 else None for j, v in enumerate(row)] for row in R]
    s = summarize(r)
    assert s["ap"] == pytest.approx((0.5 + 0.4 + 0.3 + 0.7) / 4)
    # (1,0) and (2,0) remain; (2,1) needs R_21 and R_11, both N/A.
    assert s["bwt"] == pytest.approx((-0.1 - 0.2) / 2)
    assert s["fwt"] == pytest.approx((0.1 + 0.3) / 2)


def test_all_na_gives_none():
    s = summarize([[None, None], [None, None]])
    assert s["ap"] is None and s["acc"] is None and s["bwt"] is None and s["fwt"] is None


def test_one_environment_bwt_fwt_na_with_note():
    s = summarize([[0.42]])
    assert s["ap"] == pytest.approx(0.42) and s["acc"] == pytest.approx(0.42)
    assert s["bwt"] is None and s["fwt"] is None
    assert any("one environment" in n for n in s["notes"])


def test_joint_ap_is_eq14_with_its_evaluation_as_every_row():
    # T = 2, final row [0.3, 0.1]: rows [0.3], [0.3, 0.1] -> AP = (0.3 + 0.3 + 0.1) / 3
    s = summarize([[0.3, 0.1]], joint=True)
    assert s["ap"] == pytest.approx(0.7 / 3)
    assert s["acc"] == pytest.approx(0.2)            # plain mean of the one evaluation
    assert s["bwt"] is None and s["fwt"] is None
    # the same number as a sequential method whose every row is that evaluation
    assert s["ap"] == pytest.approx(summarize([[0.3, 0.1], [0.3, 0.1]])["ap"])


def test_joint_na_environment_drops_out_with_its_terms():
    # T = 3, env 2 N/A: lower-triangle terms 0.2 | 0.2, 0.4 | 0.2, 0.4 -> 1.4 / 5
    s = summarize([[0.2, 0.4, None]], joint=True)
    assert s["ap"] == pytest.approx(1.4 / 5)
    assert s["acc"] == pytest.approx(0.3)
    assert any("[2]" in n for n in s["notes"])
    assert summarize([[None, None]], joint=True)["ap"] is None
    with pytest.raises(ValueError, match="one non-empty row"):
        summarize(R, joint=True)


def test_mean_std_sample_std():
    st = mean_std([0.5, 0.6, 0.7])
    assert st["mean"] == pytest.approx(0.6)
    assert st["std"] == pytest.approx(0.1)   # ddof = 1
    assert st["n"] == 3
    assert mean_std([0.3])["std"] is None
    assert mean_std([None, 0.3, float("nan")]) == {"mean": 0.3, "std": None, "n": 1}
    assert mean_std([None])["mean"] is None


def test_mean_matrix_skips_na_per_cell():
    m = mean_matrix([[[0.2, None]], [[0.4, None]], [[None, None]]])
    assert m[0][0] == pytest.approx(0.3)
    assert m[0][1] is None


def test_not_square_rejected():
    with pytest.raises(ValueError, match="square"):
        summarize([[0.1, 0.2]])
