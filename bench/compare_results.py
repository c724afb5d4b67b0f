"""Two result JSON files compared value by value, timings and paths left out: does a change alter what a bench computes?

Every key whose name holds one of ``--ignore``'s words (by default timings, CPU, load, the command
line and the commit) is dropped on both sides; NaN equals NaN. Prints each difference with its
path and exits 1 if there is any, 0 if the two are identical.

    .venv/bin/python -m bench.compare_results BEFORE.json AFTER.json [--ignore time cpu ...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys

IGNORE = ("time", "wall", "_s", "cpu", "elapsed", "seconds", "date", "commit", "git", "host", "load", "args",
          "command", "argv")


def strip(d, ignore=IGNORE):
    """``d`` without the keys (at any depth) whose lower-cased name contains a word of ``ignore``."""
    if isinstance(d, dict):
        return {k: strip(v, ignore) for k, v in d.items() if not any(w in k.lower() for w in ignore)}
    if isinstance(d, list):
        return [strip(v, ignore) for v in d]
    return d


def differences(a, b, path: str = "") -> list[str]:
    """Where ``a`` and ``b`` differ, as ``path: a != b`` lines (NaN equals NaN)."""
    if type(a) is not type(b):
        return [f"{path}: {a!r} != {b!r}"]
    if isinstance(a, dict):
        return [d for k in sorted(set(a) | set(b), key=str) for d in differences(a.get(k), b.get(k), f"{path}.{k}")]
    if isinstance(a, list):
        out = [] if len(a) == len(b) else [f"{path}: {len(a)} items != {len(b)}"]
        return out + [d for i, (u, v) in enumerate(zip(a, b)) for d in differences(u, v, f"{path}[{i}]")]
    if isinstance(a, float) and math.isnan(a) and math.isnan(b):
        return []
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.compare_results", description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--ignore", nargs="*", default=list(IGNORE), help="key words to leave out")
    args = ap.parse_args(argv)
    with open(args.before) as f:
        a = json.load(f)
    with open(args.after) as f:
        b = json.load(f)
    diff = differences(strip(a, tuple(args.ignore)), strip(b, tuple(args.ignore)))
    for line in diff:
        print(line)
    print(f"{args.before} vs {args.after}: " + ("identical" if not diff else f"{len(diff)} differences"))
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
