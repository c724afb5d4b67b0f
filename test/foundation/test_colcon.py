"""The README's real-install commands, run for real: this repository in ``ws/src/airloop``, the
README's ``colcon build`` line (colcon from the venv, the ROS 2 wheels as the underlay), then
``airloop_msgs`` and ``airloop_ros`` imported from the install space.

Slow (it builds the interface package with cmake: a minute or two on 2 cores).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent


def readme_install_block() -> list[str]:
    text = (REPO / "README.md").read_text()
    m = re.search(r"## On a real ROS 2 Jazzy install\s+```bash\n(.*?)```", text, re.S)
    assert m, "README.md has no 'On a real ROS 2 Jazzy install' bash block"
    return [line.strip() for line in m.group(1).splitlines() if line.strip()]


def readme_command(prefix: str) -> list[str]:
    """The README's command starting with ``prefix`` (up to a ``&&``), as argv."""
    for line in readme_install_block():
        for part in line.split("&&"):
            argv = shlex.split(part, comments=True)
            if argv[:len(prefix.split())] == prefix.split():
                return argv
    raise AssertionError(f"README's install block has no {prefix!r} command")


def copy_checkout(dest: Path) -> None:
    """The files git would ship (tracked, plus new ones it does not ignore) as a clone would have them."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                         check=True, capture_output=True).stdout
    for rel in filter(None, out.decode().split("\0")):
        src = REPO / rel
        if src.is_file():   # a tracked file deleted in the working tree is not copied
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def test_rosdep_paths_of_the_readme_find_both_packages(tmp_path):
    from catkin_pkg.packages import find_packages  # what rosdep --from-paths crawls with

    copy_checkout(tmp_path / "src" / "airloop")
    argv = readme_command("rosdep install")
    paths = argv[argv.index("--from-paths") + 1:]
    paths = paths[:next((i for i, a in enumerate(paths) if a.startswith("-")), len(paths))]
    found = set()
    for p in paths:
        found |= {pkg.name for pkg in find_packages(str(tmp_path / p)).values()}
    assert found == {"airloop_ros", "airloop_msgs"}, f"rosdep --from-paths {paths} finds {sorted(found)}"


def test_colcon_build_of_the_readme_builds_both_packages(tmp_path):
    colcon = VENV_BIN / "colcon"
    assert colcon.exists(), f"{colcon} missing: colcon-common-extensions is a dev requirement (make setup)"
    ws = tmp_path / "ws"
    copy_checkout(ws / "src" / "airloop")
    venv = VENV_BIN.parent
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}",
               # The wheels in the venv are the underlay a ROS install's setup.bash would provide; their
               # CMake exports were pointed at this interpreter by tools/setup_env.sh.
               AMENT_PREFIX_PATH=str(venv), CMAKE_PREFIX_PATH=str(venv), COLCON_HOME=str(tmp_path / "colcon_home"))
    env.pop("PYTHONPATH", None)

    argv = readme_command("colcon build")
    assert "--base-paths" in argv
    build = [str(colcon), *argv[1:], "--cmake-args", f"-DPython3_EXECUTABLE={sys.executable}", "-DBUILD_TESTING=OFF"]
    log = tmp_path / "colcon.log"
    with open(log, "w") as fh:
        proc = subprocess.run(build, cwd=ws, env=env, stdout=fh, stderr=subprocess.STDOUT, timeout=1200)
    assert proc.returncode == 0, log.read_text()[-4000:]
    assert "2 packages finished" in log.read_text()

    install = ws / "install"
    node_exe = install / "airloop_ros" / "lib" / "airloop_ros" / "airloop_node"
    assert node_exe.is_file() and os.access(node_exe, os.X_OK)
    share = install / "airloop_ros" / "share" / "airloop_ros"
    for rel in ("package.xml", "config/airloop.yaml", "config/synthetic.yaml", "launch/airloop.launch.py"):
        assert (share / rel).is_file(), rel
    probe = ("import airloop_msgs, airloop_ros\n"
             "from airloop_msgs.msg import LoopCandidate\n"
             "from rclpy.serialization import deserialize_message, serialize_message\n"
             "m = LoopCandidate(similarity=0.5, environment='lab')\n"
             "back = deserialize_message(serialize_message(m), LoopCandidate)\n"
             "assert back.environment == 'lab' and back.similarity == 0.5\n"
             "print(airloop_msgs.__file__); print(airloop_ros.__file__)\n")
    shell = f"source {shlex.quote(str(install / 'setup.bash'))} && {shlex.quote(sys.executable)} -c {shlex.quote(probe)}"
    out = subprocess.run(["bash", "-c", shell], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    msgs_file, ros_file = out.stdout.split()[-2:]
    assert Path(msgs_file).is_relative_to(install / "airloop_msgs"), msgs_file   # not the venv's copy
    assert Path(ros_file).is_relative_to(install / "airloop_ros"), ros_file       # not the source tree


def _colcon_list(ws: Path, tmp_path: Path) -> set[str]:
    env = dict(os.environ, COLCON_HOME=str(tmp_path / "colcon_home"))
    out = subprocess.run([str(VENV_BIN / "colcon"), "list", "--names-only"], cwd=ws, env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


def test_a_plain_colcon_list_finds_both_packages_with_the_shipped_workspace_defaults(tmp_path):
    """colcon stops crawling at a folder that is a package (the repository root): a plain `colcon list`
    finds airloop_ros alone; with tools/colcon_defaults.yaml copied to the workspace root, both."""
    ws = tmp_path / "ws"
    copy_checkout(ws / "src" / "airloop")
    assert _colcon_list(ws, tmp_path) == {"airloop_ros"}
    shutil.copy(REPO / "tools" / "colcon_defaults.yaml", ws / "colcon_defaults.yaml")
    assert _colcon_list(ws, tmp_path) == {"airloop_ros", "airloop_msgs"}
