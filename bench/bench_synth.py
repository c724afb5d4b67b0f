"""Benchmark the procedural world: frames per second on ONE core.

Per environment: setup time (layout + texture painting, once per environment)
and the per-frame cost of rendering (ray casting + compositing + appearance),
measured both as wall time and as process CPU time. On a shared machine the
CPU-time figure is the one that says what one core can do; wall time includes
waiting for other processes.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_synth [--frames 300] [--size 120x160] [--json out.json]
"""

from __future__ import annotations

import os

# One core: set before numpy / cv2 / torch load their thread pools.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402

from bags_tools.synth import world  # noqa: E402
from bags_tools.synth.cli import parse_size  # noqa: E402
from bench.results import write_json  # noqa: E402


def bench_env(seed: int, name: str, frames: int, size) -> dict:
    w0, c0 = time.perf_counter(), time.process_time()
    env = world.SynthEnvironment(seed, name, frames, size)
    setup_wall, setup_cpu = time.perf_counter() - w0, time.process_time() - c0
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(len(env)):
        env.render(i)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return {"env": name, "frames": frames, "setup_wall_s": round(setup_wall, 3), "setup_cpu_s": round(setup_cpu, 3),
            "fps_wall": round(frames / wall, 1), "fps_cpu": round(frames / max(cpu, 1e-9), 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_synth",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300, help="frames rendered per environment")
    ap.add_argument("--size", type=parse_size, default=(120, 160), help="HEIGHTxWIDTH")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--envs", default=",".join(world.DEFAULT_ENVIRONMENTS))
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    rows = [bench_env(args.seed, n, args.frames, args.size) for n in args.envs.split(",")]
    total = sum(r["frames"] for r in rows)
    render_wall = sum(r["frames"] / r["fps_wall"] for r in rows)
    render_cpu = sum(r["frames"] / r["fps_cpu"] for r in rows)
    summary = {"size": list(args.size), "threads": 1, "frames": total,
               "fps_wall": round(total / render_wall, 1), "fps_cpu": round(total / render_cpu, 1),
               "fps_cpu_incl_setup": round(total / (render_cpu + sum(r["setup_cpu_s"] for r in rows)), 1),
               "load_avg": list(os.getloadavg()), "cpu": platform.processor() or platform.machine(),
               "cores_online": os.cpu_count(), "per_env": rows}
    for r in rows:
        print(f"{r['env']:14s} setup {r['setup_cpu_s']:.2f} s cpu   {r['fps_cpu']:7.1f} frames/s cpu   "
              f"{r['fps_wall']:7.1f} frames/s wall")
    print(f"all {total} frames at {args.size[0]}x{args.size[1]}, 1 thread: {summary['fps_cpu']} frames/s (cpu time), "
          f"{summary['fps_wall']} frames/s (wall), {summary['fps_cpu_incl_setup']} frames/s incl. setup; "
          f"load average {summary['load_avg'][0]:.2f} on {summary['cores_online']} cores")
    if args.json:
        write_json(args.json, summary, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
