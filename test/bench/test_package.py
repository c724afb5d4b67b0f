"""bench/ is a package: every bench/*.py imports as ``bench.<name>`` without touching ``sys.path`` and without
running anything at import (each runs as ``python -m bench.<name>``); none is over 450 lines."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MODULES = sorted(p.stem for p in (ROOT / "bench").glob("*.py") if p.stem != "__init__")
MAX_LINES = 450

# Imports every module given on the command line as bench.<name>, with an argv no bench accepts: a module
# that parses its arguments (runs its main) at import exits or prints, and is reported.
_PROBE = r"""
import contextlib, importlib, io, json, sys, traceback
names, sys.argv = sys.argv[1:], ["bench-import-check", "--no-such-option-of-any-bench"]
out = {}
for name in names:
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            importlib.import_module(f"bench.{name}")
        out[name] = buf.getvalue()[-2000:]
    except BaseException as exc:  # SystemExit included: argparse ran at import
        out[name] = f"FAILED {type(exc).__name__}: {exc}\n{traceback.format_exc()[-2000:]}{buf.getvalue()[-1000:]}"
print("\n" + json.dumps(out))
"""


def _sys_path_uses(source: str) -> list[int]:
    """Lines that reach ``sys.path`` (``sys.path.insert``, ``sys.path = ...``, ``from sys import path``)."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Attribute) and node.attr == "path" and isinstance(node.value, ast.Name) \
                and node.value.id == "sys":
            lines.append(node.lineno)
        if isinstance(node, ast.ImportFrom) and node.module == "sys" and any(a.name == "path" for a in node.names):
            lines.append(node.lineno)
    return lines


def test_the_bench_folder_has_the_modules_the_issue_names():
    assert {"results", "process_memory", "sessions", "training_rate", "bench_index"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_no_bench_module_touches_sys_path_or_is_run_by_path(name):
    text = (ROOT / "bench" / f"{name}.py").read_text()
    assert _sys_path_uses(text) == [], f"bench/{name}.py reaches sys.path at lines {_sys_path_uses(text)}"
    assert "python bench/" not in text, f"bench/{name}.py says `python bench/...`: it runs as python -m bench.{name}"


@pytest.mark.parametrize("name", MODULES)
def test_no_bench_module_is_over_the_line_limit(name):
    n = len((ROOT / "bench" / f"{name}.py").read_text().splitlines())
    assert n <= MAX_LINES, f"bench/{name}.py has {n} lines (at most {MAX_LINES}): split it along its concepts"


def test_every_bench_module_imports_as_a_package_module_and_runs_nothing_at_import(tmp_path):
    # a fresh process, started away from the repository, with only the repository root on the path
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
               OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    p = subprocess.run([sys.executable, "-c", _PROBE, *MODULES], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert sorted(got) == MODULES
    failed = {k: v for k, v in got.items() if v.startswith("FAILED")}
    assert not failed, "\n\n".join(f"bench.{k}: {v}" for k, v in failed.items())
    noisy = {k: v for k, v in got.items() if v.strip()}
    assert not noisy, f"printed at import (ran something): {noisy}"
