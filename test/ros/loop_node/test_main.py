"""The console entry point as a real process: YAML params file, services over DDS, clean exit, refusals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.srv import BeginEnvironment, SaveState  # noqa: E402

from airloop_ros.testing import latest_status, wait_for

REPO = Path(__file__).resolve().parents[3]
YAML = REPO / "airloop_ros" / "config" / "airloop.yaml"
TINY_ARGS = ["-p", "model.backbone:=tiny", "-p", "model.dim:=32", "-p", "model.input_height:=32",
             "-p", "model.input_width:=32", "-p", "diagnostics.period_s:=0.2", "-p", "torch_threads:=1"]


def start(*ros_args, log):
    cmd = [sys.executable, "-m", "airloop_ros.loop_node.main", "--ros-args", "--params-file", str(YAML), *TINY_ARGS,
           *ros_args]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def test_process_serves_diagnostics_and_services_then_exits_cleanly(ros, tmp_path):
    state = tmp_path / "state.ckpt"
    log = open(tmp_path / "node.log", "w+")
    proc = start("-p", f"state_path:={state}", "-p", "autosave_period_s:=3600.0", log=log)
    try:
        probe = ros.probe()
        wait_for(lambda: latest_status(probe, "training") is not None or proc.poll() is not None, 60,
                 "diagnostics from the node process")
        assert proc.poll() is None, (tmp_path / "node.log").read_text()
        d = latest_status(probe, "training")
        assert d["method"] == "airloop" and d["model_version"] == "0"
        r = probe.call(BeginEnvironment, "begin_environment", name="lab")
        assert r.success and r.previous == "default"
        r = probe.call(SaveState, "save_state", path="", include_memory=False)
        assert r.success and r.path == str(state) and state.exists()
    finally:
        stop(proc)
        log.close()
    assert proc.returncode == 0, (tmp_path / "node.log").read_text()


def test_bad_parameter_or_unreadable_state_exit_nonzero_naming_it(tmp_path):
    bad_state = tmp_path / "state.ckpt"
    bad_state.write_bytes(b"\0" * 100)
    logs = [open(tmp_path / "param.log", "w+"), open(tmp_path / "state.log", "w+")]
    # both at once: each process start is mostly torch's import time
    procs = [start("-p", "training.method:=bogus", log=logs[0]),
             start("-p", f"state_path:={bad_state}", log=logs[1])]
    try:
        for proc in procs:
            proc.wait(60)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        for fh in logs:
            fh.close()
    out = (tmp_path / "param.log").read_text()
    assert procs[0].returncode == 1 and "training.method" in out and "bogus" in out
    out = (tmp_path / "state.log").read_text()
    assert procs[1].returncode == 1 and "state.ckpt" in out and "cannot start" in out
    assert bad_state.read_bytes() == b"\0" * 100  # never overwritten by an autosave


def test_a_second_node_on_a_state_exits_at_start_naming_the_first(ros, tmp_path):
    """Two nodes saving one state would each overwrite the other's keyframes: the second refuses to
    start and names the pid that holds the state; the first serves on."""
    states = tmp_path / "states"
    logs = [open(tmp_path / "first.log", "w+"), open(tmp_path / "second.log", "w+")]
    # relative state_path: inside state.directory, whatever the working folder (REPO here)
    args = ("-p", "state_path:=robot.ckpt", "-p", f"state.directory:={states}", "-p", "autosave_period_s:=3600.0")
    first = start(*args, log=logs[0])
    second = None
    try:
        probe = ros.probe()
        wait_for(lambda: latest_status(probe, "training") is not None or first.poll() is not None, 60,
                 "diagnostics from the first node")
        assert first.poll() is None, (tmp_path / "first.log").read_text()
        second = start(*args, log=logs[1])
        second.wait(60)
        out = (tmp_path / "second.log").read_text()
        assert second.returncode == 1 and f"pid {first.pid}" in out and str(states / "robot.ckpt") in out, out
        r = probe.call(SaveState, "save_state", path="", include_memory=False)
        assert r.success and r.path == str(states / "robot.ckpt"), r.message
    finally:
        for p in (first, second):
            if p is not None:
                stop(p)
        for fh in logs:
            fh.close()
    assert first.returncode == 0, (tmp_path / "first.log").read_text()


def test_unknown_parameters_and_a_params_file_for_another_node_are_warned_at_start(ros, tmp_path):
    other = tmp_path / "backend.yaml"
    other.write_text("airloop_pose_graph:\n  ros__parameters:\n    graph:\n      consistency_gate: 7.0\n")
    log = open(tmp_path / "node.log", "w+")
    proc = start("-p", "retrieval.min_similarty:=0.7", "--params-file", str(other), log=log)
    try:
        probe = ros.probe()
        wait_for(lambda: latest_status(probe, "training") is not None or proc.poll() is not None, 60,
                 "diagnostics from the node process")
        assert proc.poll() is None, (tmp_path / "node.log").read_text()
    finally:
        stop(proc)
        log.close()
    out = (tmp_path / "node.log").read_text()
    assert "'retrieval.min_similarty' is not a parameter of this node" in out, out
    assert "did you mean 'retrieval.min_similarity'" in out
    assert f"params file {other} has no section for this node (/airloop_node)" in out
    # the node's own file is keyed /** and raises nothing
    assert f"params file {YAML}" not in out
