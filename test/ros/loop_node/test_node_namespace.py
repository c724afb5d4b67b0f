"""Namespaces and late starts: the parameter file applies under any namespace and node name, the
input topics move with the namespace, and the latched environment reaches a node started after it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from rcl_interfaces.srv import GetParameters  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from airloop_ros.ros.qos import ENVIRONMENT_QOS  # noqa: E402
from airloop_ros.testing import wait_for  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
CONFIG = REPO / "airloop_ros" / "config"


def test_params_file_applies_under_a_namespace_and_a_new_node_name(ros, spawn, tmp_path):
    # the shipped file with one value changed, as a user edits it
    text = (CONFIG / "airloop.yaml").read_text()
    assert "      min_rotation_deg: 15.0\n" in text
    edited = tmp_path / "airloop.yaml"
    edited.write_text(text.replace("      min_rotation_deg: 15.0\n", "      min_rotation_deg: 22.5\n"))
    cmd = [sys.executable, "-m", "airloop_ros.loop_node.main", "--ros-args", "-r", "__ns:=/robot1", "-r", "__node:=loops",
           "--params-file", str(edited),
           "-p", "model.backbone:=tiny", "-p", "model.dim:=32", "-p", "model.input_height:=32",
           "-p", "model.input_width:=32", "-p", "training.enabled:=false", "-p", "torch_threads:=1"]
    with open(tmp_path / "node.log", "w") as log:   # the child keeps its own copy of the descriptor
        proc = spawn(cmd, cwd=REPO, env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=log, stderr=subprocess.STDOUT)
    probe = ros.probe()
    client = probe.create_client(GetParameters, "/robot1/loops/get_parameters")
    wait_for(lambda: client.service_is_ready() or proc.poll() is not None, 60, "/robot1/loops parameter service")
    assert proc.poll() is None, (tmp_path / "node.log").read_text()
    names = ["keyframes.min_rotation_deg", "model.backbone", "image.topic"]
    fut = client.call_async(GetParameters.Request(names=names))
    wait_for(lambda: fut.done() or proc.poll() is not None, 30, "get_parameters response")
    assert fut.done(), (tmp_path / "node.log").read_text()
    got = dict(zip(names, fut.result().values))
    assert got["keyframes.min_rotation_deg"].double_value == 22.5            # from the edited shipped file
    assert got["model.backbone"].string_value == "tiny"                      # -p after the file wins
    assert got["image.topic"].string_value == "camera/image_raw"
    # the relative inputs resolved in the namespace, not at the root
    wait_for(lambda: probe.count_subscribers("/robot1/camera/image_raw") == 1
             and probe.count_subscribers("/robot1/odom") == 1
             and probe.count_subscribers("/robot1/airloop/environment") == 1, 30, "subscriptions in /robot1")
    assert probe.count_subscribers("/camera/image_raw") == 0


def test_environment_published_before_the_node_started_arrives(ros):
    probe = ros.probe()
    pub = probe.create_publisher(String, "/airloop/environment", ENVIRONMENT_QOS)
    pub.publish(String(data="warehouse"))   # nobody is listening yet: only latching delivers it
    node = ros.airloop(training__enabled=False)
    wait_for(lambda: node.engine.environment == "warehouse", 20, "the latched environment name")
    assert node.engine.stats.counts().get("environment_switches", 0) == 1
