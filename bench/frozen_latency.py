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
both DDS hops). Reported per tree and seed: p50 / p99, candidates, images dropped, and the CPU seconds
(user + system, sampled every 0.5 s from ``/proc``) of the node and of its backend, the replay's two
processes that share the machine; per seed the ratio of this tree's p99 to the earlier one's, with the
mean and a 95 % t-interval of the paired difference of p99 (and of p50) over seeds; and per tree the
p50 / p99 of all seeds' candidates pooled (a p99 of one replay's ~50 candidates is its largest one or
two, so the pooled figure is the steadier one).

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

import numpy as np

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

    header_stamp_ns = _own("training_rate_counts").header_stamp_ns

    def relay(probe):
        def on_image(raw):   # the stamp read from the raw message: no image decoded beside the node
            t = time.monotonic()
            with lock:
                images.setdefault(header_stamp_ns(raw), t)
        probe.create_subscription(Image, "/camera/image_raw", on_image, qos_profile_sensor_data, raw=True)

    def on_candidate(name, msg):
        t = time.monotonic()
        if name == NODE:
            with lock:
                cands.append((t, ns_of(msg.query_stamp)))

    t0 = time.monotonic()
    (work / "run").mkdir()
    cpu = ProcessCpu()
    try:
        res = run_replay(work / "run", bag, {NODE: False}, n_images=len(gt), relay=relay,
                         on_candidate=on_candidate, log=lambda s: print(f"  {s}", file=sys.stderr, flush=True))
    finally:
        cpu.stop()
    with lock:
        lat = [1e3 * (t - images[q]) for t, q in cands if q in images]
        unpaired = sum(1 for _, q in cands if q not in images)
    pct = (lambda q: round(float(np.percentile(lat, q)), 2) if lat else None)
    return {"seed": seed, "frames": len(gt), "keyframes": len(res.keyframes.get(NODE, [])), "candidates": len(cands),
            "latency_unpaired": unpaired, "latency_p50_ms": pct(50), "latency_p99_ms": pct(99),
            "inputs": {str(k): str(v) for k, v in (res.inputs.get(NODE) or {}).items()},
            "wall_s": round(time.monotonic() - t0, 1), "latencies_ms": [round(x, 2) for x in lat],
            "cpu_s": cpu.seconds()}


def _own(module: str):
    """This file's own ``bench/<module>.py`` (a module that imports no other ``bench`` module): a
    worker's ``bench`` package is the other tree's."""
    import importlib.util

    name = f"_frozen_latency_{module}"
    mod = sys.modules.get(name)
    if mod is None:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parent / f"{module}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        sys.modules[spec.name] = mod
    return mod


class ProcessCpu:
    """CPU seconds of this process's children by role (``node``, ``backend``: the module each runs),
    sampled every 0.5 s until :meth:`stop` (a child's last sample before it ended)."""

    ROLES = {"node": ("airloop_ros.loop_node.main", "airloop_ros.main"),
             "backend": ("airloop_ros.backend.pose_graph_node", "airloop_ros.pose_graph_node")}

    def __init__(self, roles: dict[str, tuple[str, ...]] | None = None):
        self.roles = self.ROLES if roles is None else roles
        self._last: dict[int, tuple[str, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cpu-sampler", daemon=True)
        self._thread.start()

    def _role(self, pid: int) -> str | None:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        module = args[args.index(b"-m") + 1].decode() if b"-m" in args[:-1] else ""
        return next((r for r, mods in self.roles.items() if module in mods), None)

    def _sample(self) -> None:
        ps = _own("process_stat")
        cpu_seconds, stat_fields = ps.cpu_seconds, ps.stat_fields
        me = os.getpid()
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                f = stat_fields(int(d))
                if int(f[1]) != me:
                    continue
                role = self._role(int(d))
                if role is not None:
                    self._last[int(d)] = (role, cpu_seconds(f))
            except (OSError, IndexError, ValueError):
                continue   # gone meanwhile

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            self._sample()

    def stop(self) -> None:
        self._sample()
        self._stop.set()
        self._thread.join(5)

    def seconds(self) -> dict[str, float | None]:
        out: dict[str, float | None] = {r: None for r in self.roles}
        for role, s in list(self._last.values()):   # the sampler may be adding to it
            out[role] = round((out[role] or 0.0) + s, 2)
        return out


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
    d = paired_difference(summary["after"]["latency_p50_ms"], summary["before"]["latency_p50_ms"])
    summary["p50_paired_after_minus_before_ms"] = {"mean": d.mean, "low": d.low, "high": d.high, "n": d.n}
    for t in TREES:
        pooled = [x for r in rows[t] for x in r["latencies_ms"]]
        summary[t]["pooled_p50_ms"] = round(float(np.percentile(pooled, 50)), 2) if pooled else None
        summary[t]["pooled_p99_ms"] = round(float(np.percentile(pooled, 99)), 2) if pooled else None
        summary[t]["cpu_s"] = {role: [r.get("cpu_s", {}).get(role) for r in rows[t]] for role in ProcessCpu.ROLES}
    a, b = summary["after"]["pooled_p99_ms"], summary["before"]["pooled_p99_ms"]
    summary["pooled_p99_ratio_after_over_before"] = round(a / b, 3) if a and b else None
    out = {"args": {k: v for k, v in vars(args).items() if k != "worker"}, "before": str(roots["before"]),
           "summary": summary, "rows": rows, "wall_s": round(time.monotonic() - t0, 1)}
    write_json(args.json, out, indent=2)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
