"""Differences to Finetune paired by seed, against hand-worked values and paired_difference."""

import math

import pytest

from airloop_bench.paired import paired_to_reference
from airloop_bench.summary import summarize
from airloop_core.metrics.paired import paired_difference

T975_DF1 = 12.7062   # Student-t 97.5 % quantile, 1 degree of freedom (standard table)

FINETUNE = {0: [[0.5, 0.1], [0.3, 0.6]],    # AP 1.4/3, ACC 0.45, BWT -0.2, FWT 0.1
            1: [[0.7, 0.1], [0.5, 0.8]],    # AP 2.0/3, ACC 0.65, BWT -0.2, FWT 0.1
            2: [[0.6, 0.2], [0.4, 0.7]]}
AIRLOOP = {0: [[0.5, 0.1], [0.5, 0.6]],     # AP 1.6/3, ACC 0.55, BWT 0.0, FWT 0.1
           1: [[0.7, 0.2], [0.7, 0.9]],     # AP 2.3/3, ACC 0.80, BWT 0.0, FWT 0.2
           3: [[0.1, 0.1], [0.1, 0.1]]}     # no Finetune seed 3: never paired
JOINT = {0: [[0.3, 0.1]]}                   # AP (0.3 + 0.3 + 0.1)/3, ACC 0.2


def _groups(with_r1=True):
    groups = {}
    for method, mats, joint in (("finetune", FINETUNE, False), ("airloop", AIRLOOP, False), ("joint", JOINT, True)):
        items = []
        for seed, R in mats.items():
            cell = {"seed": seed, "joint": joint}
            sums = {"per_query": summarize(R, joint=joint)}
            if with_r1 or method != "airloop":
                sums["recall_at_1"] = summarize(R, joint=joint)
            items.append((cell, sums))
        groups[("main", method)] = items
    return groups


def test_hand_values_two_common_seeds():
    p = paired_to_reference(_groups(), ("per_query", "recall_at_1"))["main"]
    assert set(p) == {"airloop", "joint"}           # the reference is not compared with itself
    a = p["airloop"]
    assert a["seeds"] == [0, 1] and a["only_method"] == [3] and a["only_reference"] == [2]
    # AP differences: 0.2/3 and 0.3/3 -> mean 0.25/3, s_d = (0.1/3)/sqrt(2), half width t * s_d / sqrt(2)
    ap = a["per_query"]["ap"]
    half = T975_DF1 * (0.1 / 3) / math.sqrt(2) / math.sqrt(2)
    assert ap["mean"] == pytest.approx(0.25 / 3)
    assert ap["low"] == pytest.approx(0.25 / 3 - half) and ap["high"] == pytest.approx(0.25 / 3 + half)
    assert ap["n"] == 2 and ap["skipped"] == 0 and ap["excludes_zero"] is False
    # ACC differences 0.10, 0.15; BWT 0.2, 0.2 (zero spread: the interval is the point, above 0)
    assert a["per_query"]["acc"]["mean"] == pytest.approx(0.125)
    bwt = a["per_query"]["bwt"]
    assert (bwt["mean"], bwt["low"], bwt["high"]) == pytest.approx((0.2, 0.2, 0.2))
    assert bwt["excludes_zero"] is True
    assert a["per_query"]["fwt"]["mean"] == pytest.approx(0.05)
    # and the same numbers as airloop_core's paired_difference on the per-seed values
    for metric in ("ap", "acc", "bwt", "fwt"):
        ref = paired_difference([summarize(AIRLOOP[s])[metric] for s in (0, 1)],
                                [summarize(FINETUNE[s])[metric] for s in (0, 1)])
        got = a["per_query"][metric]
        assert (got["mean"], got["low"], got["high"]) == pytest.approx((ref.mean, ref.low, ref.high))


def test_one_common_seed_has_no_interval_and_joint_has_no_bwt_fwt():
    j = paired_to_reference(_groups(), ("per_query",))["main"]["joint"]
    assert j["seeds"] == [0] and j["only_reference"] == [1, 2]
    assert set(j["per_query"]) == {"ap", "acc"}
    assert j["per_query"]["ap"]["mean"] == pytest.approx(0.7 / 3 - 1.4 / 3)
    assert j["per_query"]["acc"]["mean"] == pytest.approx(0.2 - 0.45)
    assert j["per_query"]["ap"]["low"] is None and j["per_query"]["ap"]["high"] is None
    assert j["per_query"]["ap"]["n"] == 1


def test_na_seed_is_skipped_and_missing_measure_not_paired():
    groups = _groups(with_r1=False)
    # Finetune seed 1 has no FWT term left (its upper cell N/A): that seed drops out of FWT only
    cell, _ = groups[("main", "finetune")][1]
    groups[("main", "finetune")][1] = (cell, {"per_query": summarize([[0.7, None], [0.5, 0.8]]),
                                              "recall_at_1": summarize(FINETUNE[1])})
    a = paired_to_reference(groups, ("per_query", "recall_at_1"))["main"]["airloop"]
    assert "recall_at_1" not in a                       # airloop's cells hold none
    fwt = a["per_query"]["fwt"]
    assert fwt["n"] == 1 and fwt["skipped"] == 1 and fwt["mean"] == pytest.approx(0.0) and fwt["low"] is None
    assert a["per_query"]["ap"]["n"] == 2


def test_ablation_without_reference_left_out():
    groups = {("mem20", "airloop"): [({"seed": 0}, {"per_query": summarize(AIRLOOP[0])})]}
    assert paired_to_reference(groups, ("per_query",)) == {}
