"""``--preset``, ``--jobs``, ``--epochs`` and ``--validation`` through the command line."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from airloop_bench.cli import _parser, build_config, main

pytest.importorskip("bags_tools.synth.world")

TINY = ["--quick", "--synth", "0", "--synth-arg", "frames_per_env=40", "--methods", "finetune", "airloop",
        "--seeds", "0", "1", "--no-progress", "--split-mode", "blocks", "--split-block", "5",
        "--test-fraction", "0.25", "--validation", "--epochs", "2", "--steps-per-frame", "0.5"]


def _cfg(*argv):
    return build_config(_parser().parse_args(["run", "--out", "x", *argv]))


def test_forgetting_preset_then_quick_then_command_line():
    cfg, synth_args = _cfg("--preset", "forgetting")
    assert cfg.epochs == 3 and cfg.validation and cfg.evaluate == "test" and cfg.bn_mode == "frozen"
    assert synth_args["environments"][:4] == ["meadow_summer", "meadow_night", "meadow_fog", "meadow_winter"]
    assert cfg.seeds == (0, 1, 2, 3, 4) and cfg.freeze_stages == 8
    quick, synth_args = _cfg("--preset", "forgetting", "--quick", "--evaluate", "val")
    # --quick shrinks the model, the frames and the passes but keeps the preset's sequence and split
    assert quick.backbone == "tiny" and quick.max_frames_per_env == 60 and len(synth_args["environments"]) == 6
    assert quick.evaluate == "val" and quick.epochs == 1 and quick.validation and quick.bn_mode == "frozen"
    assert _cfg("--preset", "forgetting", "--quick", "--epochs", "2")[0].epochs == 2   # the command line wins


def test_adverse_preset_runs_at_the_nodes_input_size_on_named_environments():
    from airloop_ros.settings import PARAMS
    from bags_tools.synth import world

    cfg, synth_args = _cfg("--preset", "adverse")
    default = {p.name: p.default for p in PARAMS}
    assert tuple(cfg.input_size) == (default["model.input_height"], default["model.input_width"])
    envs = synth_args["environments"]
    assert world.resolve_environments(envs) == envs
    conds = [world.ENVIRONMENTS[e].condition for e in envs]
    assert [c.light == "night" for c in conds] == [True, False] * 3     # night and dense fog alternate
    assert all(c.fog_m <= 3.0 for c in conds[1::2])
    places = [world.ENVIRONMENTS[e].place for e in envs]
    assert all(a != b for a, b in zip(places, places[1:])) and sorted(set(places)) == ["city", "forest", "meadow"]
    assert cfg.epochs == 3 and cfg.validation and cfg.evaluate == "test" and cfg.store == "features"


def test_adverse_long_preset_is_adverse_with_three_times_the_frames():
    import dataclasses

    short, short_args = _cfg("--preset", "adverse")
    long_, long_args = _cfg("--preset", "adverse_long")
    assert long_args == {**short_args, "frames_per_env": 3 * short_args["frames_per_env"]}
    assert long_.methods == ("finetune", "airloop", "joint")       # what the targets compare, in an hour
    assert set(long_.methods) < set(short.methods)
    assert dataclasses.asdict(long_) == {**dataclasses.asdict(short), "methods": long_.methods}   # nothing else


def test_bad_schedule_options_exit_2(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path), "--synth", "0", "--evaluate", "val"]) == 2
    assert "validation" in capsys.readouterr().err
    assert main(["run", "--out", str(tmp_path), "--synth", "0", "--jobs", "0"]) == 2
    assert "jobs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parser().parse_args(["run", "--out", "x", "--preset", "no_such_preset"])


def test_parallel_cells_equal_serial_cells(tmp_path):
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    assert main(["run", "--out", str(serial), *TINY]) == 0
    assert main(["run", "--out", str(parallel), *TINY, "--jobs", "2"]) == 0
    a, b = (json.loads((d / "results.json").read_text()) for d in (serial, parallel))
    assert sorted(a["cells"]) == sorted(b["cells"]) == ["main__airloop__s0", "main__airloop__s1",
                                                        "main__finetune__s0", "main__finetune__s1"]
    for key in a["cells"]:
        assert a["cells"][key]["R"] == b["cells"][key]["R"], key
        assert a["cells"][key]["counters"] == b["cells"][key]["counters"]
    # two epochs: every training frame pushed once, twice its steps owed
    c = a["cells"]["main__finetune__s0"]
    n_train = sum(t["n_train"] for t in c["test_sizes"])
    assert c["counters"]["frames"] == n_train
    assert c["counters"]["steps"] + c["counters"]["skipped_steps"] == 2 * n_train // 2
    # --jobs is not part of a cell's identity: the serial folder reruns with --jobs 2 and reuses everything
    assert main(["run", "--out", str(serial), *TINY, "--jobs", "2"]) == 0
    assert json.loads((serial / "results.json").read_text())["this_invocation"]["computed_cells"] == []


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_workers_leave_when_the_parent_is_killed(tmp_path):
    # many epochs so the cells are still running when the parent dies
    argv = [sys.executable, "-m", "airloop_bench", "run", "--out", str(tmp_path / "run"), *TINY, "--jobs", "2",
            "--epochs", "1000"]
    parent = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(workers) < 2:
            # the pool's workers are the children that run spawn_main (not the resource tracker)
            workers = [c for c in _children(parent.pid)
                       if b"spawn_main" in open(f"/proc/{c}/cmdline", "rb").read()]
            time.sleep(0.2)
        assert len(workers) == 2, "the pool never started its two workers"
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers), "a worker outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for w in workers:
            try:
                os.kill(w, signal.SIGKILL)
            except OSError:
                pass
