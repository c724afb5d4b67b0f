"""The frozen node's keyframe-to-candidate latency over DDS, this tree against an earlier one, side by side.

A frozen node (``training.enabled`` false) is what most robots run between training sessions; a
change of the learning machinery must not slow it down. Per seed this bench renders the synthetic
world (``--envs``, ``--frames`` each), replays it at 10 Hz with /clock through one frozen node and its
backend with that tree's shipped synthetic preset, once with this tree's code and once with the
tree at ``--before`` (a checkout, e.g. ``git worktree add --detach /tmp/before REV``), the order
alternating per seed. Each replay runs in a fresh interpreter whose ``PYTHONPATH`` starts with that
tree, so the node and backend processes it starts run that tree's code.

Latency = the candidate's arrival at the bench's probe minus the arrival there of its query image
(the same probe, the same clock: decode, queues, pose wait, embedding, retrieval, verification and
both DDS hops). Reported per tree and seed: p50 / p99, candidates, images dropped; and per seed the
ratio of this tree's p99 to the earlier one's, with the mean and a 95 % t-interval of the paired
difference of p99 over seeds.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.frozen_latency --before /tmp/before --seeds 91 92 --frames 300 \
        --json docs/results/frozen_latency/frozen_latency.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

NODE = "airloop_frozen"
TREES = ("after", "before")


# ------------------------------------------------------------------------------------ one replay (worker)
def _replay_api():
    """(run_replay, render_bag) of the tree first on the path (the module moved in between). Chosen by that
    tree's files: an installed checkout would supply a module the tree lacks."""
    import importlib

    import airloop_ros

    moved = (Path(airloop_ros.__file__).parent / "replay" / "bag_replay.py").is_file()
    # by name: this tree has only the first; an earlier one (before the rooms) only the second
    mod = importlib.import_module("airloop_ros.replay.bag_replay" if moved else "airloop_ros.demo")
    return mod.run_replay, mod.render_bag


def worker(seed: int, envs: list[str], frames: int, work: Path) -> dict:
    """One replay with the tree on the path; its row (latencies in ms)."""
    import numpy as np
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    run_replay, render_bag = _replay_api()
    bag = work / "bag"
    gt, _ = render_bag(bag, seed, envs, frames)
    lock = threading.Lock()
    images: dict[int, float] = {}
    cands: list[tuple[float, int]] = []

    def ns_of(t) -> int:
        return int(t.sec) * 10**9 + int(t.nanosec)

    def relay(probe):
        from rclpy.serialization import deserialize_message

        def on_image(raw):
            t = time.monotonic()
            msg = deserialize_message(raw, Image)
            with lock:
                images.setdefault(ns_of(msg.header.stamp), t)
        probe.create_subscription(Image, "/camera/image_raw", on_image, qos_profile_sensor_data, raw=True)

    def on_candidate(name, msg):
        t = time.monotonic()
        if name == NODE:
            with lock:
                cands.append((t, ns_of(msg.query_stamp)))

    t0 = time.monotonic()
    (work / "run").mkdir()
    res = run_replay(work / "run", bag, {NODE: False}, n_images=len(gt), relay=relay, on_candidate=on_candidate,
                     log=lambda s: print(f"  {s}", file=sys.stderr, flush=True))
    with lock:
        lat = [1e3 * (t - images[q]) for t, q in cands if q in images]
        unpaired = sum(1 for _, q in cands if q not in images)
    pct = (lambda q: round(float(np.percentile(lat, q)), 2) if lat else None)
    return {"seed": seed, "frames": len(gt), "keyframes": len(res.keyframes.get(NODE, [])), "candidates": len(cands),
            "latency_unpaired": unpaired, "latency_p50_ms": pct(50), "latency_p99_ms": pct(99),
            "inputs": {str(k): str(v) for k, v in (res.inputs.get(NODE) or {}).items()},
            "wall_s": round(time.monotonic() - t0, 1), "latencies_ms": [round(x, 2) for x in lat]}


# ------------------------------------------------------------------------------------ the bench
def run_tree(root: Path, seed: int, envs: list[str], frames: int, work: Path) -> dict:
    """One replay in a fresh interpreter with ``root`` first on the path (this file run as a script, so
    that neither the working folder nor this tree's packages come before it)."""
    work.mkdir(parents=True)
    out = work / "row.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--seeds", str(seed), "--envs", *envs,
           "--frames", str(frames), "--json", str(out)]
    subprocess.run(cmd, check=True, env=env, cwd=str(work))
    return json.loads(out.read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.frozen_latency", description=__doc__.split("\n")[0])
    ap.add_argument("--before", help="a checkout of the earlier tree")
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--envs", nargs="+", default=["meadow_summer", "city"])
    ap.add_argument("--frames", type=int, default=500, help="frames per environment (10 Hz)")
    ap.add_argument("--json", required=True)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        row = worker(args.seeds[0], args.envs, args.frames, Path.cwd())
        Path(args.json).write_text(json.dumps(row))
        return 0
    if not args.before or not (Path(args.before) / "airloop_ros").is_dir():
        ap.error(f"--before {args.before!r}: not a checkout of this project (no airloop_ros/ in it)")
    from airloop_core.metrics.paired import paired_difference
    from bench.results import write_json
    from bench.training_rate_counts import drop_counts

    roots = {"after": Path(__file__).resolve().parents[1], "before": Path(args.before).resolve()}
    rows: dict[str, list[dict]] = {t: [] for t in TREES}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="frozen_latency_") as tmp:
        for i, seed in enumerate(args.seeds):
            for tree in (TREES if i % 2 == 0 else TREES[::-1]):
                row = run_tree(roots[tree], seed, args.envs, args.frames, Path(tmp) / f"{seed}_{tree}")
                row.update(drop_counts(row["inputs"], row["frames"]))
                rows[tree].append(row)
                print(f"[seed {seed} {tree}] p50 {row['latency_p50_ms']} ms, p99 {row['latency_p99_ms']} ms, "
                      f"{row['candidates']} candidates, {row['images_dropped']} images dropped, {row['wall_s']} s",
                      flush=True)
    p99 = {t: [r["latency_p99_ms"] for r in rows[t]] for t in TREES}
    summary = {
        t: {"latency_p50_ms": [r["latency_p50_ms"] for r in rows[t]], "latency_p99_ms": p99[t],
            "images_dropped": sum(r["images_dropped"] for r in rows[t]),
            "candidates": sum(r["candidates"] for r in rows[t])} for t in TREES}
    summary["p99_ratio_after_over_before"] = [round(a / b, 3) if a and b else None
                                              for a, b in zip(p99["after"], p99["before"])]
    d = paired_difference(p99["after"], p99["before"])
    summary["p99_paired_after_minus_before_ms"] = {"mean": d.mean, "low": d.low, "high": d.high, "n": d.n}
    out = {"args": {k: v for k, v in vars(args).items() if k != "worker"}, "before": str(roots["before"]),
           "summary": summary, "rows": rows, "wall_s": round(time.monotonic() - t0, 1)}
    write_json(args.json, out, indent=2)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
