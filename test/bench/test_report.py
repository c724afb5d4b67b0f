"""Markdown tables and aggregates built from hand-made cell files."""

import json

import pytest

from airloop_bench.cells import CellStore, cell_key
from airloop_bench.cli import main
from airloop_bench.report import JOINT_LABEL, build_results, fmt, fmt_diff, markdown, write_report

CFG = {"headline": "per_query", "backbone": "tiny", "input_size": [8, 8], "freeze_stages": 0, "store": "frames",
       "memory_size": 100, "rate_steps_per_frame": "1/8", "triplets_per_step": 4, "lr": 0.002,
       "momentum": 0.0, "variant": "paper"}


def _cell(method, seed, R, joint=False, r1=True):
    c = {"method": method, "seed": seed, "memory_size": 100, "envs": ["a", "b"], "joint": joint,
         "R": {"per_query": R, "global": R}, "timings_ms": {"store": 1.0, "step": 2.0, "whole": 3.0 + seed},
         "counters": {}, "wall_s": 0.1, "per_env": [], "test_sizes": [], "lambdas": {}, "pr_final": {}}
    if r1:   # recall@1 matrices: R scaled, so the two tables differ
        c["recall_at_1"] = [[None if v is None else v / 2 for v in row] for row in R]
    return c


def _put(store, method, seed, R, **kw):
    store.put(cell_key("main", method, seed), "x", "main", _cell(method, seed, R, **kw))


def test_table_values_and_na(tmp_path):
    store = CellStore(tmp_path)
    # finetune: AP per seed = (0.5+0.3+0.6)/3 and (0.7+0.5+0.8)/3 -> 0.4667, 0.6667; ACC 0.45, 0.65
    _put(store, "finetune", 0, [[0.5, 0.1], [0.3, 0.6]])
    _put(store, "finetune", 1, [[0.7, 0.1], [0.5, 0.8]])
    # joint, one evaluation [0.6, 0.8]: AP = (0.6 + 0.6 + 0.8) / 3, ACC = 0.7
    _put(store, "joint", 0, [[0.6, 0.8]], joint=True)
    res = build_results(tmp_path, CFG, {}, "test", ["a", "b"], [], [], [])
    e = res["summary"]["tables"]["main"]["finetune"]["per_query"]
    assert e["ap"]["mean"] == pytest.approx((1.4 / 3 + 2.0 / 3) / 2)
    assert e["ap"]["std"] == pytest.approx(abs(1.4 / 3 - 2.0 / 3) / 2 ** 0.5)
    assert e["acc"]["mean"] == pytest.approx(0.55)
    # BWT per seed: 0.3-0.5 = -0.2 and 0.5-0.7 = -0.2 -> std 0
    assert e["bwt"]["mean"] == pytest.approx(-0.2)
    assert e["bwt"]["std"] == pytest.approx(0.0)
    j = res["summary"]["tables"]["main"]["joint"]["per_query"]
    assert j["ap"]["mean"] == pytest.approx(2.0 / 3) and j["acc"]["mean"] == pytest.approx(0.7)
    md = markdown(res)
    assert "| method | AP | ACC | BWT | FWT | seeds |" in md
    assert "| Finetune | 0.567 ± 0.141 | 0.550 ± 0.141 | -0.200 ± 0.000 | 0.100 ± 0.000 | 2 |" in md
    assert f"| {JOINT_LABEL} | 0.667 | 0.700 | - | - | 1 |" in md
    # recall@1 table (R / 2): finetune AP (0.567 / 2), joint AP 0.333
    assert "## Table I, recall@1" in md
    assert "| Finetune | 0.283 ± 0.071 | 0.275 ± 0.071 | -0.100 ± 0.000 | 0.050 ± 0.000 | 2 |" in md
    assert f"| {JOINT_LABEL} | 0.333 | 0.350 | - | - | 1 |" in md
    # paired: joint and finetune share seed 0 only -> difference of that seed, no interval
    assert "Difference to Finetune, paired by seed: mean [95% interval] (per_query)" in md
    assert f"| {JOINT_LABEL} | +0.200 [N/A] | +0.250 [N/A] | - | - | 1 |" in md
    assert "Joint: only 1 seed in common with Finetune" in md
    assert "Finetune seeds [1] have no Joint cell" in md
    assert res["summary"]["timings"]["main"]["finetune"]["whole"]["mean"] == pytest.approx(3.5)
    json.dumps(res, allow_nan=False)  # strict JSON: no NaN sneaks in


def test_paired_table_interval_and_marker(tmp_path):
    store = CellStore(tmp_path)
    _put(store, "finetune", 0, [[0.5, 0.1], [0.3, 0.6]])
    _put(store, "finetune", 1, [[0.7, 0.1], [0.5, 0.8]])
    _put(store, "airloop", 0, [[0.5, 0.1], [0.5, 0.6]])   # AP +0.2/3, ACC +0.10, BWT +0.2, FWT 0
    _put(store, "airloop", 1, [[0.7, 0.2], [0.7, 0.9]])   # AP +0.3/3, ACC +0.15, BWT +0.2, FWT +0.1
    _put(store, "airloop", 2, [[0.7, 0.2], [0.7, 0.9]])   # no Finetune seed 2: not paired
    res = build_results(tmp_path, CFG, {}, "test", ["a", "b"], [], [], [])
    d = res["summary"]["paired"]["main"]["airloop"]
    assert d["seeds"] == [0, 1] and d["only_method"] == [2]
    half = 12.7062 * (0.1 / 3) / 2       # t_{0.975,1} * s_d / sqrt(n), s_d = (0.1/3)/sqrt(2), n = 2
    ap = d["per_query"]["ap"]
    assert (ap["low"], ap["high"]) == pytest.approx((0.25 / 3 - half, 0.25 / 3 + half))
    md = markdown(res)
    row = next(line for line in md.splitlines() if line.startswith("| AirLoop |") and "[" in line)
    assert row == (f"| AirLoop | {fmt_diff(ap, 2)} | +0.125 [-0.193, +0.443] | +0.200 [+0.200, +0.200] * | "
                   "+0.050 [-0.585, +0.685] | 2 |")
    assert fmt_diff(ap, 2) == f"+0.083 [{0.25 / 3 - half:+.3f}, {0.25 / 3 + half:+.3f}]"
    assert "AirLoop: seeds [2] have no Finetune cell" in md
    # all three paired tables: headline, the other form, recall@1
    for measure in ("per_query", "global", "recall_at_1"):
        assert f"mean [95% interval] ({measure})" in md


def test_cells_without_recall_at_1_skip_its_table(tmp_path):
    store = CellStore(tmp_path)
    _put(store, "finetune", 0, [[0.5, 0.1], [0.3, 0.6]], r1=False)
    _put(store, "airloop", 0, [[0.5, 0.1], [0.5, 0.6]])
    res = build_results(tmp_path, CFG, {}, "test", ["a", "b"], [], [], [])
    assert res["cells"]["main__finetune__s0"]["recall_at_1"] is None
    assert "recall_at_1" not in res["summary"]["tables"]["main"]["finetune"]
    assert "recall_at_1" in res["summary"]["tables"]["main"]["airloop"]
    assert "recall_at_1" not in res["summary"]["paired"]["main"]["airloop"]
    md = markdown(res)
    assert "Not shown: the cells of Finetune hold no recall@1" in md
    assert "(recall_at_1)" not in md
    json.dumps(res, allow_nan=False)


def test_report_subcommand_rebuilds_an_old_folder(tmp_path):
    """An older results.json (no ACC, no paired part) is rebuilt from the cells."""
    store = CellStore(tmp_path)
    _put(store, "finetune", 0, [[0.5, 0.1], [0.3, 0.6]])
    _put(store, "joint", 0, [[0.3, 0.1]], joint=True)
    res = build_results(tmp_path, CFG, {}, "test", ["a", "b"], [], [], [])
    res["summary"] = {"tables": {}, "timings": {}, "mean_R": {}}   # as if written before ACC and pairing
    write_report(tmp_path, res)
    assert main(["report", "--out", str(tmp_path)]) == 0
    new = json.loads((tmp_path / "results.json").read_text())
    assert new["summary"]["tables"]["main"]["joint"]["per_query"]["ap"]["mean"] == pytest.approx(0.7 / 3)
    assert new["summary"]["paired"]["main"]["joint"]["per_query"]["acc"]["mean"] == pytest.approx(0.2 - 0.45)
    assert f"| {JOINT_LABEL} | 0.233 | 0.200 | - | - | 1 |" in (tmp_path / "results.md").read_text()


def test_fmt():
    assert fmt(None) == "N/A"
    assert fmt({"mean": None}) == "N/A"
    assert fmt({"mean": 0.1234, "std": None}) == "0.123"
    assert fmt({"mean": 0.1234, "std": 0.01}, dash=True) == "-"
    assert fmt_diff(None, 2) == "-"
    assert fmt_diff({"mean": None}, 2) == "N/A"
    d = {"mean": 0.01, "low": -0.0004, "high": 0.02, "n": 2, "excludes_zero": False}
    assert fmt_diff(d, 2) == "+0.010 [-0.000, +0.020]"     # the sign of a bound survives rounding
    assert fmt_diff({**d, "low": 0.001, "excludes_zero": True, "n": 1}, 2) == "+0.010 [+0.001, +0.020] * (n=1)"
