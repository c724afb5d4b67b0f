"""Descriptor throughput (images/s) on this CPU, torch.inference_mode.

    .venv/bin/python -m bench.bench_descriptor [--threads N] [--backbones tiny efficientnet_lite0]
        [--batches 1 16] [--size 120 160] [--seconds 3]

Per (backbone, batch): build the model in eval mode, warm up, then time
repeated forward passes of a fixed random batch for about --seconds
(at least --min-iters passes). Reported: images/s = batch * passes / time,
and ms per pass. Inputs are already (B, 3, H, W) float tensors: the frame
conversion (frames_to_tensor) is timed separately in its own row.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch

from airloop_core.model import BACKBONES, DescriptorNet, frames_to_tensor


def time_calls(fn, seconds: float, min_iters: int) -> tuple[int, float]:
    """Run fn repeatedly for about `seconds` (at least min_iters times); (iterations, elapsed s)."""
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if n >= min_iters and dt >= seconds:
            return n, dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_descriptor",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--backbones", nargs="+", default=["tiny", "efficientnet_lite0"], choices=sorted(BACKBONES))
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 16])
    ap.add_argument("--size", nargs=2, type=int, default=[120, 160], metavar=("H", "W"))
    ap.add_argument("--seconds", type=float, default=3.0, help="timed seconds per row")
    ap.add_argument("--min-iters", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=2)
    args = ap.parse_args(argv)
    if args.threads is not None:
        if args.threads < 1:
            ap.error("--threads must be >= 1")
        torch.set_num_threads(args.threads)
    if any(b < 1 for b in args.batches):
        ap.error("--batches must be >= 1")
    h, w = args.size

    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, cpu {platform.processor() or platform.machine()}, "
          f"os.cpu_count {os.cpu_count()}, input {h}x{w}")
    print(f"{'backbone':<20}{'batch':>6}{'passes':>8}{'ms/pass':>10}{'images/s':>11}")
    rows = []
    for name in args.backbones:
        torch.manual_seed(0)
        model = DescriptorNet(name, input_size=(h, w), weights=False if name == "vgg19" else None).eval()
        for b in args.batches:
            x = torch.rand(b, 3, h, w)

            def step():
                with torch.inference_mode():
                    model(x)

            for _ in range(args.warmup):
                step()
            n, dt = time_calls(step, args.seconds, args.min_iters)
            ips = b * n / dt
            rows.append((name, b, ips))
            print(f"{name:<20}{b:>6}{n:>8}{1000 * dt / n:>10.1f}{ips:>11.1f}", flush=True)
    frames = np.random.default_rng(0).integers(0, 256, (16, 480, 640, 3), dtype=np.uint8)
    n, dt = time_calls(lambda: frames_to_tensor(frames, (h, w)), args.seconds, args.min_iters)
    print(f"{'frames_to_tensor':<20}{16:>6}{n:>8}{1000 * dt / n:>10.1f}{16 * n / dt:>11.1f}"
          f"   (480x640 uint8 -> {h}x{w})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
