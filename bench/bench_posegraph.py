"""False-loop robustness of the pose-graph backend (airloop_core.posegraph) on drifting synthetic odometry.

For each world seed and environment: the route's drifting odometry
(``bags_tools.synth.world.route_odometry``, default drift model), one keyframe
every ``--spacing`` frames, true loops from the ground truth (each query's
nearest earlier revisit within the demo's ground-truth rule, ``airloop_ros.replay.scoring.GT_DIST_M`` /
``GT_YAW_DEG``, measured with sigma 5 cm / 1 deg:
what a geometric verifier reports) and a share ``--wrong`` of false loops
(perceptual aliases: a keyframe really >= 10 m away, claimed as a small offset
with the same confident covariance). The graph is built incrementally in
keyframe order (iSAM2) with the shipped defaults, each robust kernel alone,
the consistency gate alone and neither, on the clean and the contaminated
loop sets; the table gives ATE (RMSE after SE(3)
alignment, ``airloop_core.metrics.ate``) of the raw odometry and of each
optimised trajectory, all from one run.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_posegraph [--seeds 0 1 2] [--wrong 0.1] [--json out.json]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from airloop_core.metrics.ate import ate
from airloop_core.posegraph import PoseGraph, Rejected
from airloop_ros.replay.scoring import GT_DIST_M, GT_YAW_DEG
from bags_tools.synth import world
from bags_tools.synth.loops import true_loops, wrong_loops
from bench.results import write_json

# label -> PoseGraph options; "default" is PoseGraph() as shipped (Cauchy 5 + consistency gate 50, loops the
# gate cannot check held for a second consistent one); with consistency_gate None nothing is held.
CONFIGS = {
    "default": {},
    "cauchy5": {"robust_kernel": "cauchy", "robust_param": 5.0, "consistency_gate": None},
    "cauchy1": {"robust_kernel": "cauchy", "robust_param": 1.0, "consistency_gate": None},
    "dcs10": {"robust_kernel": "dcs", "robust_param": 10.0, "consistency_gate": None},
    "huber": {"robust_kernel": "huber", "robust_param": 1.345, "consistency_gate": None},
    "gate_only": {"robust_kernel": "none"},
    "none": {"robust_kernel": "none", "consistency_gate": None},
}


def run_graph(options, odom, cov, stamps, loops) -> tuple[np.ndarray, float, int]:
    """(optimised poses, seconds, loops left out) of the graph built in keyframe order; left out:
    refused, or held for a corroborating loop that never came (expired or still held at the end)."""
    g = PoseGraph(**options)
    by_query: dict[int, list] = {}
    for e in loops:
        by_query.setdefault(e.query, []).append(e)
    t0 = time.perf_counter()
    for i in range(len(odom)):
        g.add_keyframe(i, stamps[i], odom[i], cov[i])
        for e in by_query.get(i, []):
            try:
                g.add_loop(e.query, e.match, e.relative_pose_match_query, e.covariance)
            except Rejected:
                pass  # counted below, with those held and never added
    return g.trajectory()[2], time.perf_counter() - t0, len(loops) - g.n_loops


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_posegraph", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[10, 11, 12])
    ap.add_argument("--envs", nargs="+", default=list(world.DEFAULT_ENVIRONMENTS))
    ap.add_argument("--frames", type=int, default=world.DEFAULT_FRAMES_PER_ENV)
    ap.add_argument("--spacing", type=int, default=10, help="frames per keyframe")
    ap.add_argument("--wrong", type=float, default=0.1, help="false loops as a share of all loops")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = []
    for seed in args.seeds:
        for name in args.envs:
            gt_all, track = world.route_odometry(seed, name, args.frames)
            idx = np.arange(0, args.frames, args.spacing)
            gt, odom, cov = gt_all[idx], track.poses[idx], track.pose_covariance[idx]
            stamps = idx / world.DEFAULT_RATE_HZ
            rng = np.random.default_rng([seed, 99])
            loops = true_loops(gt, rng, GT_DIST_M, GT_YAW_DEG)
            if not loops:
                continue
            n_wrong = max(1, int(round(args.wrong * len(loops) / (1 - args.wrong))))
            mixed = sorted(loops + wrong_loops(gt, n_wrong, rng), key=lambda e: e.query)
            row = {"seed": seed, "env": name, "keyframes": len(gt), "true_loops": len(loops),
                   "wrong_loops": n_wrong, "odom_ate": ate(odom, gt).rmse}
            for label, options in CONFIGS.items():
                for tag, ls in (("clean", loops), ("wrong", mixed)):
                    est, secs, refused = run_graph(options, odom, cov, stamps, ls)
                    row[f"{label}_{tag}"] = ate(est, gt).rmse
                    row[f"{label}_{tag}_s"] = secs
                    row[f"{label}_{tag}_refused"] = refused
            rows.append(row)
            print(f"seed {seed} {name:14s} kf {len(gt)} loops {len(loops)}+{n_wrong} wrong  odom ATE "
                  f"{row['odom_ate']:.2f} m  " + "  ".join(
                      f"{k}: {row[f'{k}_clean']:.2f}/{row[f'{k}_wrong']:.2f}" for k in CONFIGS), flush=True)
    if not rows:
        print("no route with loops", file=sys.stderr)
        return 1
    print(f"\nATE (m), median over {len(rows)} routes (seeds {args.seeds}); clean / with "
          f"{100 * args.wrong:.0f} % false loops; ratio = with false loops / clean:")
    print(f"  raw odometry          {np.median([r['odom_ate'] for r in rows]):.2f}")
    for k, options in CONFIGS.items():
        c = np.array([r[f"{k}_clean"] for r in rows])
        w = np.array([r[f"{k}_wrong"] for r in rows])
        refused_true = sum(r[f"{k}_clean_refused"] for r in rows)
        print(f"  {k:9s} {options}\n            clean {np.median(c):.2f}  with false loops {np.median(w):.2f}  "
              f"ratio median {np.median(w / c):.2f} max {np.max(w / c):.2f}  "
              f"optimised <= half odometry: {int(np.sum(c <= 0.5 * np.array([r['odom_ate'] for r in rows])))}"
              f"/{len(rows)} clean; true loops left out {refused_true}")
    t = np.median([r["default_clean_s"] / r["keyframes"] for r in rows])
    print(f"  time per keyframe (default, clean, incl. loops): {1e3 * t:.2f} ms median")
    if args.json:
        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
