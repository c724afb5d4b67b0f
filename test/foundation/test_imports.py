"""Every import of a project module resolves, the lazy ones inside functions included.

A module imported only when a code path runs (``make demo``'s next day, a bench's ``main``) is not
checked by importing the package; this walks the source of the product, the benches and the tests
and resolves each ``from X import Y`` and ``import X`` of a project package in a fresh interpreter.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

CODE = r"""
import ast, importlib, pathlib, sys
PROJECT = ("airloop_core", "airloop_ros", "bags_tools", "airloop_bench", "bench")
bad, seen = [], 0
for top in PROJECT + ("test",):
    for path in sorted(pathlib.Path(top).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                    and node.module.split(".")[0] in PROJECT:
                seen += 1
                try:
                    mod = importlib.import_module(node.module)
                except Exception as exc:
                    bad.append(f"{path}:{node.lineno}: {node.module}: {exc!r}")
                    continue
                for alias in node.names:
                    if alias.name == "*" or hasattr(mod, alias.name):
                        continue
                    try:
                        importlib.import_module(f"{node.module}.{alias.name}")
                    except Exception:
                        bad.append(f"{path}:{node.lineno}: {node.module} has no {alias.name}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] in PROJECT:
                        seen += 1
                        try:
                            importlib.import_module(alias.name)
                        except Exception as exc:
                            bad.append(f"{path}:{node.lineno}: {alias.name}: {exc!r}")
print(seen)
print("\n".join(bad))
sys.exit(1 if bad else 0)
"""


def test_every_project_import_resolves():
    proc = subprocess.run([sys.executable, "-c", CODE], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert int(proc.stdout.split()[0]) > 1000   # the walk read the tree, not an empty folder
