"""Markdown tables and aggregates built from hand-made cell files."""

import json

import pytest

from airloop_bench.cells import CellStore, cell_key
from airloop_bench.report import build_results, fmt, markdown


def _cell(method, seed, R, joint=False):
    return {"method": method, "seed": seed, "memory_size": 100, "envs": ["a", "b"], "joint": joint,
            "R": {"per_query": R, "global": R}, "recall_at_1": R, "timings_ms": {"store": 1.0, "step": 2.0, "whole": 3.0 + seed},
            "counters": {}, "wall_s": 0.1, "per_env": [], "test_sizes": [], "lambdas": {}, "pr_final": {}}


def test_table_values_and_na(tmp_path):
    store = CellStore(tmp_path)
    # finetune: AP per seed = (0.5+0.3+0.6)/3 and (0.7+0.5+0.8)/3 -> 0.4667, 0.6667
    store.put(cell_key("main", "finetune", 0), "x", "main", _cell("finetune", 0, [[0.5, 0.1], [0.3, 0.6]]))
    store.put(cell_key("main", "finetune", 1), "x", "main", _cell("finetune", 1, [[0.7, 0.1], [0.5, 0.8]]))
    store.put(cell_key("main", "joint", 0), "x", "main", _cell("joint", 0, [[0.6, 0.8]], joint=True))
    cfg = {"headline": "per_query", "backbone": "tiny", "input_size": [8, 8], "freeze_stages": 0, "store": "frames",
           "memory_size": 100, "rate_steps_per_frame": "1/8", "triplets_per_step": 4, "lr": 0.002,
           "momentum": 0.0, "variant": "paper"}
    res = build_results(tmp_path, cfg, {}, "test", ["a", "b"], [], [], [])
    e = res["summary"]["tables"]["main"]["finetune"]["per_query"]
    assert e["ap"]["mean"] == pytest.approx((1.4 / 3 + 2.0 / 3) / 2)
    assert e["ap"]["std"] == pytest.approx(abs(1.4 / 3 - 2.0 / 3) / 2 ** 0.5)
    # BWT per seed: 0.3-0.5 = -0.2 and 0.5-0.7 = -0.2 -> std 0
    assert e["bwt"]["mean"] == pytest.approx(-0.2)
    assert e["bwt"]["std"] == pytest.approx(0.0)
    md = markdown(res)
    assert "| Finetune | 0.567 ± 0.141 | -0.200 ± 0.000 | 0.100 ± 0.000 | 2 |" in md
    assert "| Joint | 0.700 | - | - | 1 |" in md
    assert res["summary"]["timings"]["main"]["finetune"]["whole"]["mean"] == pytest.approx(3.5)
    json.dumps(res, allow_nan=False)  # strict JSON: no NaN sneaks in


def test_fmt():
    assert fmt(None) == "N/A"
    assert fmt({"mean": None}) == "N/A"
    assert fmt({"mean": 0.1234, "std": None}) == "0.123"
    assert fmt({"mean": 0.1234, "std": 0.01}, dash=True) == "-"
