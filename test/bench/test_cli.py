"""End to end: a --quick run on a tiny synthetic stream, resume, and bad input."""

import json
import os

import numpy as np
import pytest

from airloop_bench.cli import main
from airloop_bench.report import fmt

synth = pytest.importorskip("bags_tools.synth.world")

QUICK = ["--quick", "--synth", "0", "--synth-arg", "frames_per_env=60", "--methods", "finetune", "airloop",
         "joint", "--seeds", "0", "1", "--no-progress", "--split-mode", "blocks", "--split-block", "6"]


def _hand_summary(R):
    """Paper eq. 14 written out with loops (independent of the package's code)."""
    T = len(R)
    ap = sum(R[i][j] for i in range(T) for j in range(i + 1)) / (T * (T + 1) / 2)
    bwt = sum(R[i][j] - R[j][j] for i in range(1, T) for j in range(i)) / (T * (T - 1) / 2)
    fwt = sum(R[i][j] for i in range(T) for j in range(i + 1, T)) / (T * (T - 1) / 2)
    return ap, bwt, fwt


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    assert main(["run", "--out", str(out), *QUICK]) == 0
    return out


def test_outputs_exist_and_are_consistent(run_dir):
    for name in ("results.json", "results.md", "R_per_query.png", "R_global.png", "pr_curves.png"):
        assert (run_dir / name).is_file(), name
    res = json.loads((run_dir / "results.json").read_text())
    assert sorted(res["cells"]) == sorted(f"main__{m}__s{s}" for m in ("finetune", "airloop", "joint") for s in (0, 1))
    assert res["provenance"]["versions"]["torch"]
    assert "commit" in res["provenance"]["git"]
    md = (run_dir / "results.md").read_text()
    table = res["summary"]["tables"]["main"]
    for method, label in (("finetune", "Finetune"), ("airloop", "AirLoop")):
        cells = [res["cells"][f"main__{method}__s{s}"] for s in (0, 1)]
        for form in ("per_query", "global"):
            per_seed = []
            for c in cells:
                R = c["R"][form]
                assert len(R) == 2 and all(len(row) == 2 for row in R)
                assert all(v is not None and 0.0 <= v <= 1.0 for row in R for v in row)
                per_seed.append(_hand_summary(R))
            for k, metric in enumerate(("ap", "bwt", "fwt")):
                vals = [p[k] for p in per_seed]
                stat = table[method][form][metric]
                assert stat["mean"] == pytest.approx(np.mean(vals))
                assert stat["std"] == pytest.approx(np.std(vals, ddof=1))
            acc = [np.mean(c["R"][form][-1]) for c in cells]   # ACC: mean of the final row
            assert table[method][form]["acc"]["mean"] == pytest.approx(np.mean(acc))
            row = f"| {label} | " + " | ".join(fmt(table[method][form][m]) for m in ("ap", "acc", "bwt", "fwt"))
            assert row in md
    # joint: one final row over both environments; AP = eq. 14 with that row as both rows
    # ((R_T0) + (R_T0 + R_T1)) / 3, ACC = plain mean of the row; no BWT/FWT
    j = res["cells"]["main__joint__s0"]["R"]["per_query"]
    assert len(j) == 1 and len(j[0]) == 2
    finals = [res["cells"][f"main__joint__s{s}"]["R"]["per_query"][0] for s in (0, 1)]
    assert table["joint"]["per_query"]["ap"]["mean"] == pytest.approx(np.mean([(2 * r[0] + r[1]) / 3 for r in finals]))
    assert table["joint"]["per_query"]["acc"]["mean"] == pytest.approx(np.mean([np.mean(r) for r in finals]))
    assert "| Joint (AP: eq. 14 with its one evaluation as every row) |" in md and "| - | - |" in md
    # timings table from the learner's step timings
    t = res["summary"]["timings"]["main"]["airloop"]
    assert t["whole"]["mean"] > 0 and t["store"]["mean"] > 0
    assert "Headline metric: **per-query" in md


def test_resume_skips_finished_cells_and_recomputes_removed(run_dir):
    cells = run_dir / "cells"
    before = {p.name: os.stat(p).st_mtime_ns for p in cells.glob("*.json")}
    removed = cells / "main__airloop__s1.json"
    old_R = json.loads(removed.read_text())["R"]
    removed.unlink()
    assert main(["run", "--out", str(run_dir), *QUICK]) == 0
    res = json.loads((run_dir / "results.json").read_text())
    assert res["this_invocation"]["computed_cells"] == ["main__airloop__s1"]
    assert len(res["this_invocation"]["reused_cells"]) == 5
    after = {p.name: os.stat(p).st_mtime_ns for p in cells.glob("*.json")}
    for name, mtime in before.items():
        if name != removed.name:
            assert after[name] == mtime, f"{name} was rewritten"
    assert removed.is_file()
    # same seed, same config -> the recomputed cell reproduces the removed one
    assert json.loads(removed.read_text())["R"] == old_R


def test_other_config_in_same_folder_refused(run_dir, capsys):
    rc = main(["run", "--out", str(run_dir), *QUICK, "--lr", "0.1"])
    assert rc == 2 or rc == 1
    assert "another configuration" in capsys.readouterr().err


def test_unknown_method_exit_2(tmp_path, capsys):
    rc = main(["run", "--out", str(tmp_path), "--synth", "0", "--quick", "--methods", "finetune", "bogus"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "bogus" in err and "airloop" in err and "rmas" in err  # lists the valid methods


def test_missing_bag_one_line_nonzero(tmp_path, capsys):
    rc = main(["run", "--out", str(tmp_path / "o"), "--bag", str(tmp_path / "nope"), "--quick"])
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bag not found" in err and "nope" in err


def _records(env, n, spread, t0):
    from bags_tools.records import FrameRecord

    rng = np.random.default_rng(len(env))
    out = []
    for i in range(n):
        img = rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)
        pose = np.array([i * spread, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        out.append(FrameRecord(stamp=t0 + i * 0.1, env=env, image=img, index=i, pose=pose))
    return out


def test_bag_env_without_test_positives_is_na(tmp_path):
    from bags_tools.frames import write_bag

    # "near": frames 1 m apart (positives); "far": 50 m apart, so no test pair is within 10 m.
    recs = _records("near", 40, 1.0, 1.0) + _records("far", 40, 50.0, 10.0)
    bag = tmp_path / "bag"
    write_bag(recs, bag, quiet=True)
    out = tmp_path / "out"
    assert main(["run", "--out", str(out), "--bag", str(bag), "--quick", "--methods", "finetune",
                 "--seeds", "0", "--no-progress"]) == 0
    res = json.loads((out / "results.json").read_text())
    R = res["cells"]["main__finetune__s0"]["R"]["per_query"]
    assert R[0][1] is None and R[1][1] is None          # column of 'far' is N/A, not 0
    assert R[0][0] is not None
    s = res["summary"]["tables"]["main"]["finetune"]["per_query"]
    assert s["ap"]["mean"] == pytest.approx((R[0][0] + R[1][0]) / 2)
    assert s["fwt"]["mean"] is None                       # its only term is the N/A cell
    md = (out / "results.md").read_text()
    assert "N/A" in md and "'far': its test split has no positive pair" in md


def test_bag_single_environment_bwt_fwt_na(tmp_path):
    from bags_tools.frames import write_bag

    bag = tmp_path / "bag1"
    write_bag(_records("only", 40, 1.0, 1.0), bag, quiet=True)
    out = tmp_path / "out1"
    assert main(["run", "--out", str(out), "--bag", str(bag), "--quick", "--methods", "finetune",
                 "--seeds", "0", "--no-progress"]) == 0
    md = (out / "results.md").read_text()
    assert "| Finetune | " in md and "| N/A | N/A | 1 |" in md
    assert "single environment: BWT and FWT are N/A" in md


def test_report_subcommand_rebuilds(run_dir):
    (run_dir / "results.md").unlink()
    assert main(["report", "--out", str(run_dir)]) == 0
    assert (run_dir / "results.md").is_file()



def test_other_input_in_same_folder_refused(run_dir, capsys):
    args = [a if a != "frames_per_env=60" else "frames_per_env=50" for a in QUICK]
    assert main(["run", "--out", str(run_dir), *args]) == 2
    assert "another input" in capsys.readouterr().err
