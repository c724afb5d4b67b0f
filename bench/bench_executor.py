"""Which rclpy executor keeps the node fed: MultiThreadedExecutor vs SingleThreadedExecutor, side by side.

The same synthetic world bag (``airloop-bags synth``'s default drifting world, the synthetic
preset, learning on) is replayed at its real rate through one ``airloop_node`` spun by each
executor in turn (the order alternates per seed; a fresh process each time). Reported per run:
images taken, images dropped because the worker's queue was full, keyframes, verified
candidates, and the node process's CPU seconds (user + system, ``/proc``) over the whole run;
then, per seed, the multi / single ratios of CPU and keyframes. The node's own ``main`` uses
the single-threaded executor (``airloop_ros/ros/service_worker.py`` says why).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_executor [--seeds 32] [--envs meadow_summer,city]
        [--frames-per-env 500] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from airloop_ros.replay.bag_replay import NODES, render_bag, run_replay
from airloop_ros.replay.scoring import GT_DIST_M, GT_YAW_DEG, evaluate_verified
from bench.results import write_json
from bench.seed_runs import work_folder

# The node's process life cycle (airloop_ros.ros.process.run) with a MultiThreadedExecutor as main used
# it before (4 threads): the only difference to ``python -m airloop_ros.loop_node.main``.
_MULTI = ("import sys; from rclpy.executors import MultiThreadedExecutor; "
          "from airloop_ros.loop_node.main import _airloop_node; from airloop_ros.ros.process import run; "
          "sys.exit(run('airloop_node', _airloop_node, lambda: MultiThreadedExecutor(num_threads=4)))")


def argv_for(executor: str):
    def rewrite(cmd: list[str]) -> list[str]:
        assert cmd[1:3] == ["-m", "airloop_ros.loop_node.main"], cmd
        return cmd if executor == "single" else [cmd[0], "-c", _MULTI, *cmd[3:]]
    return rewrite


def run_one(seed: int, executor: str, envs: list[str], frames: int) -> dict:
    with work_folder(f"bench_executor_{executor}", seed) as work:
        gt, _ = render_bag(work / "bag", seed, envs, frames)
        name = NODES[0]
        t0 = time.monotonic()
        res = run_replay(work, work / "bag", {name: True}, n_images=len(gt), node_argv=argv_for(executor),
                         log=lambda s: print(f"[seed {seed} {executor}] {s}", flush=True))
        inputs = res.inputs[name]
        ver = evaluate_verified(res.matches[name], gt, GT_DIST_M, GT_YAW_DEG)
        return {"seed": seed, "executor": executor, "frames": len(gt), "wall_s": round(time.monotonic() - t0, 1),
                "images": int(inputs.get("images", 0)),
                "image_queue_full": int(inputs.get("dropped.image_queue_full", 0)),
                "dropped": {k: v for k, v in inputs.items() if k.startswith("dropped.")},
                "keyframes": len(res.keyframes[name]), "verified": sum(v["verified"] for v in ver.values()),
                "verified_correct": sum(v["correct"] for v in ver.values()),
                "cpu_s": round(res.cpu_s[name], 1), "load_end": os.getloadavg()[0]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_executor", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[32])
    ap.add_argument("--envs", default="meadow_summer,city")
    ap.add_argument("--frames-per-env", type=int, default=500)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    print(f"load average at start: {os.getloadavg()}", flush=True)
    rows = []
    for i, seed in enumerate(args.seeds):
        order = ("multi", "single") if i % 2 == 0 else ("single", "multi")
        for ex in order:
            rows.append(run_one(seed, ex, envs, args.frames_per_env))
            print(json.dumps(rows[-1]), flush=True)
    print("\n| seed | executor | images | image_queue_full | keyframes | verified | node CPU s | wall s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']} | {r['executor']} | {r['images']} | {r['image_queue_full']} | {r['keyframes']} "
              f"| {r['verified']} | {r['cpu_s']} | {r['wall_s']} |")
    print("\n| seed | CPU multi / single | keyframes multi / single |")
    print("|---|---|---|")
    for seed in args.seeds:
        m = next(r for r in rows if r["seed"] == seed and r["executor"] == "multi")
        s = next(r for r in rows if r["seed"] == seed and r["executor"] == "single")
        print(f"| {seed} | {m['cpu_s'] / max(s['cpu_s'], 1e-9):.2f} | {m['keyframes'] / max(s['keyframes'], 1):.2f} |")
    if args.json:
        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
