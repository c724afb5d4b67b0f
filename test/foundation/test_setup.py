"""tools/setup_env.sh: missing build tools stop it with one clear line."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SETUP = REPO / "tools" / "setup_env.sh"
# What the script needs before it checks the build tools.
BASE_TOOLS = ["bash", "dirname", "env"]


def _python311() -> str:
    base = Path(sys.base_prefix) / "bin" / "python3.11"
    if not base.exists():
        pytest.skip(f"no base python3.11 at {base}")
    return str(base)


def _bin_without(tmp_path: Path, missing: str) -> Path:
    """A PATH folder with the tools of this machine except ``missing``."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    for tool in BASE_TOOLS + ["cmake", "make", "gcc", "g++"]:
        if tool == missing:
            continue
        found = shutil.which(tool)
        if found is None:
            pytest.skip(f"{tool} not on this machine")
        (bindir / tool).symlink_to(found)
    (bindir / "python3.11").symlink_to(_python311())
    return bindir


@pytest.mark.parametrize(
    "missing, apt",
    [("cmake", "apt-get install cmake"), ("gcc", "build-essential"),
     ("g++", "build-essential"), ("make", "apt-get install make")],
)
def test_missing_tool_is_one_clear_line(tmp_path, missing, apt):
    bindir = _bin_without(tmp_path, missing)
    env = {"PATH": str(bindir), "HOME": str(tmp_path)}
    proc = subprocess.run([str(bindir / "bash"), str(SETUP)], env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert missing in lines[0] and apt in lines[0], lines[0]
    assert "CMake Error" not in proc.stderr and proc.stdout == ""

