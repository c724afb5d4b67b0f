"""bench.paired_runs: methods of two runs paired by seed, against hand-worked values."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench import paired_runs


def _run(folder: Path, method: str, acc_by_seed: dict, bwt=None) -> Path:
    folder.mkdir()
    cells = {f"main__{method}__s{s}": {"ablation": "main", "method": method, "seed": s,
                                       "summary": {"per_query": {"acc": v, "bwt": bwt}}}
             for s, v in acc_by_seed.items()}
    cells["mem__x__s0"] = {"ablation": "memory", "method": method, "seed": 0,
                           "summary": {"per_query": {"acc": 99.0, "bwt": 0.0}}}
    (folder / "results.json").write_text(json.dumps({"cells": cells}))
    return folder


def test_pairs_only_common_seeds_of_the_main_ablation(tmp_path, capsys):
    a = _run(tmp_path / "a", "airloop", {0: 0.30, 1: 0.32, 2: 0.31, 7: 0.9}, bwt=0.01)
    b = _run(tmp_path / "b", "joint", {0: 0.28, 1: 0.31, 2: 0.27})
    assert paired_runs.main([f"{a}:airloop", f"{b}:joint", "--metrics", "acc", "bwt"]) == 0
    out = capsys.readouterr().out
    # differences 0.02, 0.01, 0.04: mean 0.0233, sd 0.01528, t(2) 4.303 -> half-width 0.0380
    assert "acc: +0.023 [-0.015, +0.061]  (seeds 0, 1, 2)" in out
    assert "bwt: N/A" in out   # joint has no BWT


def test_bad_side_and_missing_run_are_named(tmp_path):
    with pytest.raises(SystemExit):
        paired_runs.main(["no_colon", "x:y"])
    with pytest.raises(SystemExit, match="no results.json"):
        paired_runs.main([f"{tmp_path}:airloop", f"{tmp_path}:joint"])
