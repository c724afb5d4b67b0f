"""Multi-session: yesterday's map still works today. Two sessions of the synthetic meadow over DDS.

Per world seed: session 1 replays ``--day1`` (default meadow_summer) through ``airloop_node``
(synthetic preset, ``retrieval.within_environment:=false``) and its backend; the node's state
(model, memory, keyframe database) and the backend's graph are saved at the end. Session 2 is
another bag, ``--day2`` (default meadow_winter: the same place under snow and overcast light, where
the ORB features do not match yesterday's and the verifier falls back to registering the keyframes'
depth samples), stamped after session 1 (its clock moves on): a
fresh node process started from session 1's state (``load_on_start``) and a fresh backend
started from session 1's graph (``graph.load_dir``). Both sessions are run twice, learning node
(training on in both) and frozen node (training off in both), in separate replays.

Reported per seed and node (session 2 only):
- cross-session candidates (query today, match yesterday), how many verified, verified precision
  (the two keyframes within ``--gt-dist`` m / ``--gt-yaw`` deg by ground truth: the meadow
  environments share one layout and frame) and verified pose error;
- cross-session recall: today's keyframes with a correct verified cross-session candidate over
  today's keyframes that have a true revisit among yesterday's;
- anchoring: ATE of today's optimised keyframes in the backend's (yesterday's) map frame against
  the ground truth with ONE rigid alignment fitted on yesterday's keyframes (a session that is not
  tied to the old map lies anywhere, so its error is large), next to today's raw odometry under
  the same alignment and today's ATE aligned on its own;
- the paired difference learning - frozen of cross-session recall over the seeds, with a 95 %
  t-interval.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_multisession [--seeds 41 42 43] [--frames 400]
        [--day1 meadow_summer] [--day2 meadow_winter] [--top-k K] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from airloop_core.geometry import pose_error, relative_pose
from airloop_core.groundtruth import same_place
from airloop_core.metrics.ate import ate, umeyama_alignment
from airloop_core.metrics.paired import paired_difference
from airloop_ros.replay.bag_replay import backend_name, render_bag, run_replay
from airloop_ros.replay.scoring import GT_DIST_M, GT_YAW_DEG
from bench.results import write_json
from bench.seed_runs import work_folder

CROSS = {"retrieval.within_environment": "false"}


def nearest(keys: np.ndarray, ns: np.ndarray) -> np.ndarray:
    hi = np.clip(np.searchsorted(keys, ns), 1, len(keys) - 1)
    return np.where(np.abs(keys[hi] - ns) < np.abs(keys[hi - 1] - ns), keys[hi], keys[hi - 1])


def session_pair(seed: int, learning: bool, args, bags: dict, work: Path) -> dict:
    """Run day 1 then day 2 for one node kind; the day-2 figures."""
    name = "airloop_learning" if learning else "airloop_frozen"
    bname = backend_name(name)
    w1, w2 = work / f"{name}_day1", work / f"{name}_day2"
    w1.mkdir()
    w2.mkdir()
    log = lambda s: print(f"[seed {seed} {name}] {s}", flush=True)  # noqa: E731
    gt1, _ = bags["day1"]
    extra = {**CROSS, **({"verification.top_k": str(args.top_k)} if args.top_k else {})}
    run_replay(w1, w1.parent / "bag_day1", {name: learning}, n_images=len(gt1), node_extra=extra,
               include_memory=True, log=log)
    for f in w1.iterdir():  # yesterday's state file and its keyframe store, where today's node looks
        if f.name.startswith(f"{name}.ckpt"):
            shutil.copy2(f, w2 / f.name)
    gt2, _ = bags["day2"]
    res = run_replay(w2, w2.parent / "bag_day2", {name: learning}, n_images=len(gt2),
                     node_extra={**extra, "load_on_start": "true"},
                     backend_extra={"graph.load_dir": str(w1 / bname)}, include_memory=True, log=log)
    gt = {**gt1, **gt2}
    day1 = set(gt1)
    k1 = np.array(sorted(gt1))
    # today's keyframes and which of them truly revisit a keyframe of yesterday's
    kf2 = [(ns, env) for ns, env in res.keyframes[name] if ns in gt2]
    kf1 = [ns for ns, _ in res.keyframes[name] if ns in day1]
    p1 = np.array([gt1[n][1] for n in kf1]).reshape(-1, 7)
    revisit = {ns for ns, _ in kf2 if len(p1) and same_place(gt2[ns][1], p1, args.gt_dist, args.gt_yaw).any()}
    cross = [m for m in res.matches[name] if m.query_stamp_ns in gt2 and m.match_stamp_ns in day1]
    ver = [m for m in cross if m.verified]
    correct, t_err, r_err, n_correct = set(), [], [], 0
    for m in ver:
        q, r = gt[m.query_stamp_ns][1], gt[m.match_stamp_ns][1]
        if same_place(q, r, args.gt_dist, args.gt_yaw):
            correct.add(m.query_stamp_ns)
            n_correct += 1
        if m.pose is not None:
            te, re = pose_error(np.asarray(m.pose), relative_pose(r, q))
            t_err.append(te)
            r_err.append(re)
    out = {"keyframes_day2": len(kf2), "revisits_day2": len(revisit), "cross_candidates": len(cross),
           "cross_verified": len(ver), "cross_verified_correct": n_correct,
           "verified_precision": n_correct / len(ver) if ver else float("nan"),
           "cross_recall": len(correct & revisit) / len(revisit) if revisit else float("nan"),
           "t_err_p95": float(np.percentile(t_err, 95)) if t_err else float("nan"),
           "r_err_p95": float(np.percentile(r_err, 95)) if r_err else float("nan"),
           "images_day2": res.inputs[name].get("images"),
           "dropped_day2": {k: v for k, v in res.inputs[name].items() if k.startswith("dropped.")},
           "backend": {k: res.backend_status.get(bname, {}).get(k)
                       for k in ("session_keyframes_loaded", "graph_keyframes", "loops_added", "loops_held",
                                 "session_start", "segments")}}
    traj = res.backend.get(bname)
    if traj is not None:
        st, opt, odo = traj
        ns = nearest(np.array(sorted(gt)), np.rint(np.asarray(st) * 1e9).astype(np.int64))
        g = np.array([gt[n][1][:3] for n in ns])
        old = np.isin(ns, k1)
        new = ~old
        if old.sum() >= 3 and new.sum() >= 3:
            R, t, _ = umeyama_alignment(opt[old, :3], g[old])
            est_opt = opt[new, :3] @ R.T + t
            est_odo = odo[new, :3] @ R.T + t
            out["anchored_ate_opt"] = float(np.sqrt(np.mean(np.sum((est_opt - g[new]) ** 2, 1))))
            out["anchored_ate_odom"] = float(np.sqrt(np.mean(np.sum((est_odo - g[new]) ** 2, 1))))
            out["day2_ate_opt_self"] = ate(opt[new, :3], g[new]).rmse
            out["day2_ate_odom_self"] = ate(odo[new, :3], g[new]).rmse
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_multisession", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[41, 42, 43])
    ap.add_argument("--frames", type=int, default=400, help="frames per session")
    ap.add_argument("--day1", default="meadow_summer")
    ap.add_argument("--day2", default="meadow_winter")
    ap.add_argument("--gt-dist", type=float, default=GT_DIST_M)
    ap.add_argument("--gt-yaw", type=float, default=GT_YAW_DEG)
    ap.add_argument("--nodes", nargs="+", choices=("learning", "frozen"), default=["learning", "frozen"])
    ap.add_argument("--top-k", type=int, default=None,
                    help="verification.top_k of both sessions' nodes (default: the node's)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    print(f"load average at start: {os.getloadavg()}", flush=True)
    results = []
    for seed in args.seeds:
        with work_folder("bench_multisession", seed) as work:
            t0 = time.monotonic()
            bags = {"day1": render_bag(work / "bag_day1", seed, [args.day1], args.frames)}
            # the next day: stamps continue a day later
            start2 = 1_700_000_000.0 + 86400.0
            bags["day2"] = render_bag(work / "bag_day2", seed, [args.day2], args.frames, start_stamp=start2)
            row = {"seed": seed, "day1": args.day1, "day2": args.day2, "frames": args.frames, "top_k": args.top_k}
            for kind in args.nodes:
                row[kind] = session_pair(seed, kind == "learning", args, bags, work)
                print(json.dumps({kind: row[kind]}), flush=True)
            row["wall_s"] = round(time.monotonic() - t0, 1)
            results.append(row)
    f = lambda x: "-" if x is None or x != x else f"{x:.2f}"  # noqa: E731
    print("\n| seed | node | today's kf | revisits | cross cand | verified | v.prec | cross recall | m p95 | deg p95 "
          "| anchored ATE odom | anchored ATE opt | today ATE odom / opt (own alignment) | loaded kf |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        for kind in args.nodes:
            d = r[kind]
            print(f"| {r['seed']} | {kind} | {d['keyframes_day2']} | {d['revisits_day2']} | {d['cross_candidates']} "
                  f"| {d['cross_verified']} | {f(d['verified_precision'])} | {f(d['cross_recall'])} "
                  f"| {f(d['t_err_p95'])} | {f(d['r_err_p95'])} | {f(d.get('anchored_ate_odom'))} "
                  f"| {f(d.get('anchored_ate_opt'))} | {f(d.get('day2_ate_odom_self'))} / "
                  f"{f(d.get('day2_ate_opt_self'))} | {d['backend'].get('session_keyframes_loaded')} |")
    if set(args.nodes) == {"learning", "frozen"}:
        d = paired_difference([r["learning"]["cross_recall"] for r in results],
                              [r["frozen"]["cross_recall"] for r in results])
        print(f"\ncross-session recall, learning - frozen, paired over seeds (95 % t): {d}")
    if args.json:
        write_json(args.json, results, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
