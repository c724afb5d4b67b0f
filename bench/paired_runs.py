"""Paired differences between methods of one or two benchmark runs, seed by seed.

    .venv/bin/python -m bench.paired_runs RUN_A:METHOD_A RUN_B:METHOD_B [--measure per_query]
        [--metrics acc ap bwt]

``RUN`` is an ``airloop_bench run`` output folder (its ``results.json``). For
every metric, d_s = metric(A, seed s) - metric(B, seed s) over the seeds both
ran, with mean and Student-t 95 % interval (``airloop_core.metrics.paired``).
``airloop_bench`` pairs every method with Finetune inside one run; this pairs
what it does not: AirLoop against Joint, or a method against the untrained
start run on its own (``--lr 1e-9``, another folder). Metrics a side does not
define (Joint's BWT) are N/A.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from pathlib import Path

from airloop_core.metrics.paired import paired_difference

MEASURES = ("per_query", "global", "recall_at_1")


@functools.lru_cache(maxsize=None)
def _cells(run: Path) -> dict:
    path = run / "results.json"
    if not path.is_file():
        raise SystemExit(f"paired_runs: no results.json in {run}")
    return json.loads(path.read_text())["cells"]


def per_seed(run: Path, method: str, measure: str, metric: str) -> dict[int, float]:
    """{seed: value} of one method's main-ablation cells (N/A values left out)."""
    cells = _cells(run)
    out = {}
    for cell in cells.values():
        if cell["ablation"] == "main" and cell["method"] == method:
            v = cell["summary"][measure].get(metric)
            if v is not None and math.isfinite(v):
                out[int(cell["seed"])] = float(v)
    return out


def _side(text: str) -> tuple[Path, str]:
    run, sep, method = text.rpartition(":")
    if not sep or not run or not method:
        raise argparse.ArgumentTypeError(f"expected RUN_FOLDER:METHOD, got {text!r}")
    return Path(run), method


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.paired_runs", description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=_side, metavar="RUN_A:METHOD_A")
    ap.add_argument("b", type=_side, metavar="RUN_B:METHOD_B")
    ap.add_argument("--measure", choices=MEASURES, default="per_query")
    ap.add_argument("--metrics", nargs="+", default=["acc", "ap", "bwt"])
    args = ap.parse_args(argv)
    (run_a, m_a), (run_b, m_b) = args.a, args.b
    print(f"{m_a} ({run_a}) minus {m_b} ({run_b}), {args.measure}, paired by seed")
    for metric in args.metrics:
        a, b = per_seed(run_a, m_a, args.measure, metric), per_seed(run_b, m_b, args.measure, metric)
        seeds = sorted(set(a) & set(b))
        if not seeds:
            print(f"  {metric}: N/A (no seed with a value on both sides)")
            continue
        d = paired_difference([a[s] for s in seeds], [b[s] for s in seeds])
        interval = "no interval" if not math.isfinite(d.low) else f"[{d.low:+.3f}, {d.high:+.3f}]"
        mark = " *" if d.excludes_zero else ""
        print(f"  {metric}: {d.mean:+.3f} {interval}{mark}  (seeds {', '.join(map(str, seeds))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
