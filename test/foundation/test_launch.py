"""launch/airloop.launch.py: installed by setup.py, names executables and files the package ships,
starts the pose-graph backend only as its argument and the install say; with ``launch`` importable,
the description is generated for real."""

from __future__ import annotations

import importlib.util
import os
import runpy
from pathlib import Path

import pytest
import setuptools

REPO = Path(__file__).resolve().parents[2]
LAUNCH = REPO / "launch" / "airloop.launch.py"


def load_launch_module():
    spec = importlib.util.spec_from_file_location("airloop_launch", LAUNCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)   # no launch imports at module level: works without ROS
    return mod


@pytest.fixture
def setup_kwargs(monkeypatch):
    """What setup.py passes to setuptools.setup (run for real, setup() itself captured)."""
    got = {}
    monkeypatch.setattr(setuptools, "setup", lambda **kw: got.update(kw))
    monkeypatch.chdir(REPO)
    runpy.run_path(str(REPO / "setup.py"))
    return got


def test_setup_installs_the_launch_file_and_the_files_it_names(setup_kwargs):
    mod = load_launch_module()
    installed = {dest: files for dest, files in setup_kwargs["data_files"]}
    assert "launch/airloop.launch.py" in installed[f"share/{mod.PACKAGE}/launch"]
    config = installed[f"share/{mod.PACKAGE}/config"]
    assert f"airloop_ros/{mod.DEFAULT_PARAMS}" in config    # the default params_file is shipped
    for files in installed.values():
        for f in files:
            assert (REPO / f).is_file(), f
    scripts = dict(tuple(x.strip() for x in s.split("=")) for s in setup_kwargs["entry_points"]["console_scripts"])
    assert mod.NODE_EXECUTABLE in scripts
    for exe in (mod.NODE_EXECUTABLE, mod.POSE_GRAPH_EXECUTABLE):   # the backend is optional: checked if named
        if exe in scripts:
            module, _, func = scripts[exe].partition(":")
            assert importlib.util.find_spec(module) is not None, scripts[exe]
            assert f"def {func}(" in (REPO / (module.replace(".", "/") + ".py")).read_text(), scripts[exe]
    assert setup_kwargs["name"] == mod.PACKAGE


def test_pose_graph_backend_follows_the_argument_and_the_install(tmp_path):
    mod = load_launch_module()
    lib = tmp_path / "lib" / "airloop_ros"
    lib.mkdir(parents=True)
    assert not mod.include_pose_graph("auto", str(lib))
    assert not mod.include_pose_graph("false", str(lib))
    with pytest.raises(RuntimeError, match=mod.POSE_GRAPH_EXECUTABLE):
        mod.include_pose_graph("true", str(lib))
    exe = lib / mod.POSE_GRAPH_EXECUTABLE
    exe.write_text("#!/bin/sh\n")
    assert not mod.include_pose_graph("auto", str(lib))   # present but not executable: not installed
    os.chmod(exe, 0o755)
    assert mod.include_pose_graph("auto", str(lib)) and mod.include_pose_graph("true", str(lib))
    assert not mod.include_pose_graph("false", str(lib))
    with pytest.raises(ValueError, match="pose_graph"):
        mod.include_pose_graph("yes", str(lib))


def test_launch_description_generates_where_launch_is_installed():
    pytest.importorskip("launch", reason="the ROS 2 'launch' package is not installed (no wheel on PyPI)")
    pytest.importorskip("launch_ros", reason="launch_ros is not installed")
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    try:
        get_package_share_directory("airloop_ros")
    except PackageNotFoundError:
        pytest.skip("airloop_ros is not in the ament index (colcon build and source install/setup.bash)")
    from launch.actions import DeclareLaunchArgument
    ld = load_launch_module().generate_launch_description()
    args = [e.name for e in ld.entities if isinstance(e, DeclareLaunchArgument)]
    assert args == ["namespace", "params_file", "use_sim_time", "pose_graph"]


def test_parameters_leave_the_files_values_unless_an_argument_sets_them():
    mod = load_launch_module()
    det, back = mod.node_parameters("/p/synthetic.yaml", "", {"image_topic": "", "odom_topic": ""}, "", "/tmp/g")
    # no use_sim_time override: the preset's true stands; the backend never reads the detector's file
    assert det == ["/p/synthetic.yaml"] and back == [{"output.dir": "/tmp/g"}]
    det, back = mod.node_parameters("/p/a.yaml", "True", {"image_topic": "/stereo/left/image_raw"},
                                    "/p/graph.yaml", "")
    assert det == ["/p/a.yaml", {"image.topic": "/stereo/left/image_raw", "use_sim_time": True}]
    assert back == ["/p/graph.yaml", {"use_sim_time": True}]
    with pytest.raises(ValueError, match="use_sim_time"):
        mod.node_parameters("/p/a.yaml", "yes", {}, "", "")
    with pytest.raises(ValueError, match="imag_topic"):
        mod.node_parameters("/p/a.yaml", "", {"imag_topic": "x"}, "", "")
