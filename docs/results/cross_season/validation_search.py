"""The validation search behind bench.cross_season's defaults: settings tried on the validation split.

Each CONFIG is a string of bench.cross_season flags; it runs exactly as

    .venv/bin/python -m bench.cross_season --data DIR --split validation --seeds 100 101 CONFIG

would (the same functions), except that configurations with the same --freeze-stages share the trunk
features (computed once: they do not depend on the seed or the training settings). Results are merged
into OUT by configuration string; configurations already there are skipped, so stages can be added.

    OMP_NUM_THREADS=1 .venv/bin/python docs/results/cross_season/validation_search.py \\
        --data ../shared/data/nordland64 --out docs/results/cross_season/validation.json "--lr 0.01" ...
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
from airloop_core.atomic import atomic_write_text  # noqa: E402
from bench import cross_season  # noqa: E402

SEEDS = ("100", "101")   # validation seeds: never the test seeds 0-4


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("configs", nargs="+", help="bench.cross_season flags, one quoted string per configuration")
    a = ap.parse_args(argv)
    done = json.loads(a.out.read_text()) if a.out.exists() else {"seeds": list(map(int, SEEDS)), "runs": {}}
    routes = {}
    for config in a.configs:
        key = " ".join(shlex.split(config)) or "(defaults)"
        if key in done["runs"]:
            print(f"{key}: done already", file=sys.stderr)
            continue
        args = cross_season.build_parser().parse_args(
            ["--data", a.data, "--split", "validation", "--seeds", *SEEDS, *shlex.split(config)])
        cross_season.torch.set_num_threads(args.threads)
        rk = cross_season._route_key(args)
        if rk not in routes:
            routes = {rk: cross_season.prepare(args)}   # one route at a time: they are large
        print(f"{key}:", file=sys.stderr, flush=True)
        r = cross_season.run(args, routes[rk])
        done["runs"][key] = {"summary": r["summary"], "args": r["args"], "wall_s": r["wall_s"],
                             "seeds": [{k: row[k] for k in ("seed", "learning_r1", "frozen_r1", "steps_run",
                                                            "weight_change", "triplet_first_tenth",
                                                            "triplet_last_tenth", "train_s")}
                                       for row in r["seeds"]]}
        atomic_write_text(a.out, json.dumps(done, indent=2) + "\n")
        s = r["summary"]
        print(f"  learning {s['learning_r1']:.4f} frozen {s['frozen_r1']:.4f} diff {s['paired']['mean']:+.4f} "
              f"({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
