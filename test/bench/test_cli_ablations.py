"""Ablation subcommands and option sources (YAML, --lambda) on --quick runs."""

import json

import pytest

from airloop_bench.cli import main

pytest.importorskip("bags_tools.synth.world")


def test_ablate_memory_and_relational(tmp_path):
    base = ["--quick", "--synth", "0", "--synth-arg", "frames_per_env=60", "--seeds", "0", "--no-progress",
            "--split-mode", "blocks", "--split-block", "6"]
    out = tmp_path / "mem"
    assert main(["ablate-memory", "--out", str(out), *base, "--memory-sizes", "20", "40"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert sorted(res["cells"]) == ["mem20__airloop__s0", "mem40__airloop__s0"]
    assert res["cells"]["mem20__airloop__s0"]["memory_size"] == 20
    assert (out / "ap_vs_memory.png").is_file()
    ap20 = res["memory_ablation"]["airloop"]["20"]["per_query"]["mean"]
    assert ap20 == pytest.approx(res["cells"]["mem20__airloop__s0"]["summary"]["per_query"]["ap"])
    assert "M=20 | M=40" in (out / "results.md").read_text()

    out = tmp_path / "rel"
    assert main(["ablate-relational", "--out", str(out), *base]) == 0
    md = (out / "results.md").read_text()
    assert "Table III" in md
    for label in ("| KD |", "| MAS |", "| AirLoop w/o RMAS (RKD) |", "| AirLoop w/o RKD (RMAS) |", "| Finetune |"):
        assert label in md


def test_lambda_and_yaml_config(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("memory_size: 50\nlambdas: {rmas: 7}\ntest_pos_dist: 12.5\n")
    out = tmp_path / "y"
    base = ["--quick", "--synth", "0", "--synth-arg", "frames_per_env=40", "--seeds", "0", "--no-progress",
            "--methods", "airloop"]
    assert main(["run", "--out", str(out), "--config", str(cfg), "--lambda", "airloop.rkd=0.5", *base]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["memory_size"] == 50                   # YAML over --quick
    assert res["config"]["label_cfg"]["test_pos_dist"] == 12.5
    assert res["cells"]["main__airloop__s0"]["lambdas"] == {"rmas": 7.0, "rkd": 0.5}
    bad = tmp_path / "bad.yaml"
    bad.write_text("memory_sizee: 3\n")
    assert main(["run", "--out", str(out), "--config", str(bad), *base]) == 2
