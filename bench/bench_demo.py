"""``make demo`` over several world seeds: does the learning node beat the frozen one, paired by seed?

What it measures: for each world seed, the demo's synthetic world (``airloop_ros.replay.bag_replay.render_bag``:
the demo's environments, frames per environment and odometry drift unless changed) is replayed
with ``airloop_ros.replay.bag_replay.run_replay`` through ``airloop_learning`` (training on) and
``airloop_frozen`` (``training.enabled`` false), both with the synthetic preset
(``airloop_ros/config/synthetic.yaml``, what ``make demo`` uses) plus any ``--node-param``, each
feeding its own pose-graph backend. Each node is scored with the demo's own functions
(``demo.evaluate`` with the preset's retrieval exclusion, ``demo.evaluate_verified``), per
environment and as the mean over environments: R@100P, candidate precision, recall, the number of
verified candidates and their precision. Means over environments take the environments where the
value is defined (a ratio with nothing to count is NaN and left out).

How: by default one replay per node (the learning node alone, then the frozen one alone; which
goes first alternates by seed), so the two do not share the CPU; ``--together`` runs both in one
replay exactly as ``make demo`` does. Every replay reports the images its node received of the
bag's, the frames its stamps show missing, the inputs it dropped (by reason: images, verification
jobs), its CPU and wall time, so a starved run shows.
Then, paired over seeds, learning minus frozen: the mean difference and its Student-t 95 %
interval (``airloop_core.metrics.paired.paired_difference``) of the mean-over-environments
R@100P (the headline), of the other means, and of each environment's R@100P; "within noise"
when the interval contains 0.

Each run happens in a ROS domain of its own (random); every process started is stopped
(``run_replay``); the work folders (bags, states, logs) are removed unless ``--keep``.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_demo [--seeds 51 52 53 54 55]
        [--envs meadow_summer,meadow_winter,city] [--frames-per-env 240] [--odom-noise 1.0]
        [--play-rate 1.0] [--together] [--node-param KEY:=VALUE ...] [--json out.json] [--keep]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from airloop_core.metrics.paired import paired_difference
from airloop_ros.replay.bag_replay import NODES, PRESET, render_bag, run_replay
from airloop_ros.replay.demo import add_world_arguments
from airloop_ros.replay.scoring import evaluate, evaluate_verified
from airloop_ros.settings import read_params_file
from bench.results import jsonable, write_json
from bench.seed_runs import environments, node_params, own_ros_domain, work_folder

LEARNING, FROZEN = NODES
# (key, label): what each node is scored on, per environment and as the mean over environments.
METRICS = (("r_at_100p", "R@100P"), ("precision", "cand. prec"), ("recall", "recall"),
           ("verified", "verified"), ("verified_precision", "v. prec"))


def env_scores(cand: dict, ver: dict, envs: list[str]) -> dict[str, dict]:
    """Per environment the :data:`METRICS` of one node (NaN where the node made no keyframe there)."""
    nan = float("nan")
    out = {}
    for env in envs:
        c, v = cand.get(env), ver.get(env, {})
        out[env] = {"keyframes": c["keyframes"] if c else 0, "revisits": c["revisits"] if c else 0,
                    "candidates": c["predicted"] if c else 0,
                    "r_at_100p": c["r_at_100p"] if c else nan, "precision": c["precision"] if c else nan,
                    "recall": c["recall"] if c else nan, "verified": int(v.get("verified", 0)),
                    "verified_precision": v.get("precision", nan),
                    # each verified loop outside the ground-truth rule: how far off, and its pose error
                    "wrong_verified": v.get("wrong", [])}
    return out


def env_mean(per_env: dict[str, dict], key: str) -> float:
    vals = [r[key] for r in per_env.values() if r[key] == r[key]]
    return float(np.mean(vals)) if vals else float("nan")


def node_row(name: str, res, gt: dict, envs: list[str], args, excl_s: float, excl_n: int, wall_s: float) -> dict:
    """One node's scores and health from one replay."""
    kfs = [(ns, env, gt[ns][1]) for ns, env in res.keyframes[name] if ns in gt]
    cand = evaluate(kfs, res.matches[name], args.threshold, args.gt_dist, args.gt_yaw, excl_s, excl_n)
    ver = evaluate_verified(res.matches[name], gt, args.gt_dist, args.gt_yaw)
    per_env = env_scores(cand, ver, envs)
    inputs = res.inputs.get(name) or {}
    return {"images": int(inputs.get("images", 0)), "frames": len(gt),
            # frames the stamps imply but that never arrived (lost before the node's queue)
            "frames_missing": int(inputs.get("image_frames_missing", 0)),
            "dropped": {k[len("dropped."):]: int(v) for k, v in inputs.items() if k.startswith("dropped.")},
            "keyframes": len(kfs), "model_version": res.model_version.get(name),
            # keyframes the node labelled with an environment not in --envs (not scored above)
            "keyframes_other_env": {env: c["keyframes"] for env, c in cand.items() if env not in envs},
            "cpu_s": round(res.cpu_s.get(name, float("nan")), 1), "wall_s": round(wall_s, 1),
            "envs": per_env, "mean": {k: env_mean(per_env, k) for k, _ in METRICS}}


def run_seed(index: int, seed: int, args, envs: list[str], extra: dict, excl_s: float, excl_n: int,
             work: Path) -> dict:
    bag = work / "bag"
    t0 = time.monotonic()
    gt, _ = render_bag(bag, seed, envs, args.frames_per_env, odom_noise=args.odom_noise)
    print(f"[seed {seed}] rendered {len(gt)} frames in {time.monotonic() - t0:.0f} s", flush=True)
    if args.together:
        groups = [(LEARNING, FROZEN)]
    else:  # alternate which node replays first so neither always gets the fresher machine
        groups = [(LEARNING,), (FROZEN,)] if index % 2 == 0 else [(FROZEN,), (LEARNING,)]
    out = {"seed": seed, "frames": len(gt), "order": [list(g) for g in groups], "nodes": {}}
    for group in groups:
        sub = work / "_".join(n.split("_", 1)[1] for n in group)
        sub.mkdir()
        t1 = time.monotonic()
        res = run_replay(sub, bag, {n: n == LEARNING for n in group}, play_rate=args.play_rate,
                         n_images=len(gt), node_extra=extra,
                         log=lambda s, g=group: print(f"[seed {seed} {'+'.join(g)}] {s}", flush=True))
        wall = time.monotonic() - t1
        for name in group:
            out["nodes"][name] = node_row(name, res, gt, envs, args, excl_s, excl_n, wall)
            r = out["nodes"][name]
            print(f"[seed {seed}] {name}: replay {wall:.0f} s; images {r['images']} of {len(gt)} "
                  f"({r['frames_missing']} missing by stamps); dropped "
                  f"{r['dropped'] or 'none'}; keyframes {r['keyframes']} (other environments "
                  f"{r['keyframes_other_env'] or 'none'}); model v{r['model_version']}; "
                  f"node CPU {r['cpu_s']} s; mean R@100P {_f(r['mean']['r_at_100p'])}; "
                  f"load average {os.getloadavg()[0]:.2f}", flush=True)
    out["wall_s"] = round(time.monotonic() - t0, 1)
    return out


def learning_minus_frozen(results: list[dict], get) -> dict:
    """``get(node row)`` of the learning node minus the frozen one, paired over the seeds' results."""
    a = [get(r["nodes"][LEARNING]) for r in results]
    b = [get(r["nodes"][FROZEN]) for r in results]
    d = paired_difference(a, b)
    return {"mean": d.mean, "low": d.low, "high": d.high, "n": d.n, "skipped": d.skipped,
            "excludes_zero": d.excludes_zero, "learning": a, "frozen": b}


def paired(results: list[dict], envs: list[str]) -> dict:
    """Learning minus frozen over seeds: the means of :data:`METRICS` and each environment's R@100P."""
    out = {f"mean.{k}": learning_minus_frozen(results, lambda row, k=k: row["mean"][k]) for k, _ in METRICS}
    for env in envs:
        out[f"{env}.r_at_100p"] = learning_minus_frozen(results, lambda row, env=env: row["envs"][env]["r_at_100p"])
    return out


def _f(x, w=0, d=3):
    return f"{'-':>{w}}" if x is None or x != x else f"{x:{w}.{d}f}"


def _sf(x):
    return "-" if x is None or x != x else f"{x:+.3f}"


def verdict(p: dict) -> str:
    if p["n"] < 2:
        return f"{p['n']} seed(s): no interval"
    if p["excludes_zero"]:
        return "learning better" if p["mean"] > 0 else "frozen better"
    if p["low"] == p["high"] == 0:
        return "within noise (equal on every seed)"
    return "within noise"


def tables(results: list[dict], pairs: dict, envs: list[str]) -> str:
    lines = ["Per seed and node (per environment, then the mean over environments)", "",
             "| seed | node | environment | kf | revisits | cand | " + " | ".join(lab for _, lab in METRICS) + " |",
             "|" + "---|" * (6 + len(METRICS))]
    for r in results:
        for name in (LEARNING, FROZEN):
            row = r["nodes"][name]
            for env, e in [*row["envs"].items(), ("mean", None)]:
                vals = row["mean"] if e is None else e
                counts = ("", "", "") if e is None else (e["keyframes"], e["revisits"], e["candidates"])
                # verified is a count per environment, a mean (one decimal) over them
                cells = [(str(vals[k]) if e is not None else _f(vals[k], d=1)) if k == "verified"
                         else _f(vals[k]) for k, _ in METRICS]
                lines.append(f"| {r['seed']} | {name} | {env} | {' | '.join(map(str, counts))} | "
                             + " | ".join(cells) + " |")
    lines += ["", ("Replays (a node that received fewer images than the bag's frames, or dropped inputs, e.g. "
               "verification_queue_full, was short of CPU)"), "",
              "| seed | node | replayed with | images / frames | missing by stamps | dropped | keyframes "
              "| model version | node CPU s | replay wall s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for name in (LEARNING, FROZEN):
            row = r["nodes"][name]
            group = next(g for g in r["order"] if name in g)
            drops = ", ".join(f"{k} {v}" for k, v in row["dropped"].items() if v) or "none"
            lines.append(f"| {r['seed']} | {name} | {'+'.join(group)} | {row['images']} / {row['frames']} "
                         f"| {row['frames_missing']} | {drops} | {row['keyframes']} | {row['model_version']} "
                         f"| {row['cpu_s']} | {row['wall_s']} |")
    lines += ["", f"Learning minus frozen, paired over seeds {[r['seed'] for r in results]} "
              "(mean, Student-t 95 % interval)", "",
              "| quantity | mean diff | 95 % interval | seeds | verdict |", "|---|---|---|---|---|"]
    labels = dict(METRICS)
    keys = ["mean.r_at_100p"] + [f"{env}.r_at_100p" for env in envs] + [f"mean.{k}" for k, _ in METRICS[1:]]
    for key in keys:
        p = pairs[key]
        scope, metric = key.split(".", 1)
        name = f"{labels[metric]} ({'mean over environments' if scope == 'mean' else scope})"
        if key == "mean.r_at_100p":
            name = f"**{name}** (headline)"
        skipped = f" ({p['skipped']} skipped)" if p["skipped"] else ""
        lines.append(f"| {name} | {_sf(p['mean'])} | [{_sf(p['low'])}, {_sf(p['high'])}] | {p['n']}{skipped} "
                     f"| {verdict(p)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_demo", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[51, 52, 53, 54, 55],
                    help="world seeds (default: seeds no test or other benchmark uses)")
    add_world_arguments(ap)
    ap.add_argument("--together", action="store_true",
                    help="both nodes in one replay, as `make demo` does (default: one replay per node)")
    ap.add_argument("--node-param", action="append", default=[], metavar="KEY:=VALUE",
                    help="extra -p for both nodes (repeatable)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--keep", action="store_true", help="keep the work folders (bags, states, logs, graphs)")
    args = ap.parse_args(argv)
    extra = node_params(ap, args.node_param)
    envs = environments(ap, args.seeds, args.envs, args.frames_per_env, "--frames-per-env")
    p = read_params_file(PRESET)
    p.update(extra)  # the exclusion the nodes run with is the one they are scored with
    excl_s, excl_n = float(p["retrieval.exclude_recent_s"]), int(p["retrieval.exclude_recent_keyframes"])
    domain = own_ros_domain()
    print(f"load average at start: {os.getloadavg()}; ROS_DOMAIN_ID {domain}; "
          f"{'together' if args.together else 'one replay per node'}; node params {extra or 'preset only'}; "
          f"exclusion {excl_s} s / {excl_n} keyframes", flush=True)
    t0 = time.monotonic()
    results = []
    for i, seed in enumerate(args.seeds):
        with work_folder("bench_demo", seed, args.keep) as work:
            results.append(run_seed(i, seed, args, envs, extra, excl_s, excl_n, work))
        print(f"[seed {seed}] done in {results[-1]['wall_s']} s", flush=True)
    pairs = paired(results, envs)
    print()
    print(tables(results, pairs, envs))
    print(f"\ntotal {time.monotonic() - t0:.0f} s")
    if args.json:
        doc = {"config": {"seeds": args.seeds, "envs": envs, "frames_per_env": args.frames_per_env,
                          "odom_noise": args.odom_noise, "play_rate": args.play_rate, "threshold": args.threshold,
                          "gt_dist": args.gt_dist, "gt_yaw": args.gt_yaw, "together": args.together,
                          "node_params": extra, "exclude_recent_s": excl_s, "exclude_recent_keyframes": excl_n,
                          "preset": "airloop_ros/config/synthetic.yaml"},
               "seeds": results, "paired_learning_minus_frozen": pairs}
        write_json(args.json, jsonable(doc))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
