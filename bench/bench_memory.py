"""Benchmark the similarity-aware memory: store (push) and sample time per step.

Paper Table II (GPU, authors' code): memory store 66.5 ms, memory sample
23.4 ms per training step. Here, on CPU with numpy:

- store: time of one ``SimilarityMemory.push`` of a 120x160x3 uint8 frame into
  a FULL memory (M = 1000 by default), i.e. overwrite the oldest slot and
  relabel its row/column against all 999 others. The reference pushes 8 frames
  per step, so "per step" = 8 pushes is also reported.
- sample: time of one ``TripletSampler.sample`` (4 triplets = 12 images'
  slots) plus gathering those 12 items from the memory (``items``).

Labelers: PoseLabeler (frames on a 2 m-spaced loop of radius 150 m, heading
along the track) and FrameOffsetLabeler (index = frame number). With
``--covisibility`` also the push time of CovisibilityLabeler on the real
TartanAir depth maps (../shared/data/tartanair_office2_tiny) with room-scale
varied poses, depth stored at 60x80 (sampling cost does not depend on the labeler).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_memory [--json out.json]
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
from airloop_core.geometry import matrix_to_pose, pose_to_matrix
from airloop_core.memory import (
    CovisibilityLabeler,
    FrameMeta,
    FrameOffsetLabeler,
    PoseLabeler,
    SimilarityMemory,
    TripletSampler,
    ned_to_camera_pose,
)
from bench.results import write_json

FRAME_SHAPE = (120, 160, 3)


def loop_pose(k: int) -> np.ndarray:
    """Pose k on a circle of radius 150 m, 2 m apart, facing along the track."""
    r, step = 150.0, 2.0
    th = k * step / r
    yaw = th + math.pi / 2
    return np.array([r * math.cos(th), r * math.sin(th), 0.0, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


def stats_ms(times, cpu=None) -> dict:
    """Wall-clock median/p99 (and CPU-time p99: wall p99 far above it is preemption)."""
    t = 1e3 * np.asarray(times)
    out = {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)), "n": int(t.size)}
    if cpu is not None:
        c = 1e3 * np.asarray(cpu)
        out.update(cpu_median_ms=float(np.median(c)), cpu_p99_ms=float(np.percentile(c, 99)))
    return out


class Timer:
    """Collects wall (perf_counter) and CPU (process_time) durations."""

    def __init__(self):
        self.wall, self.cpu = [], []

    def __enter__(self):
        self._w, self._c = time.perf_counter(), time.process_time()

    def __exit__(self, *exc):
        self.wall.append(time.perf_counter() - self._w)
        self.cpu.append(time.process_time() - self._c)

    def stats(self) -> dict:
        return stats_ms(self.wall, self.cpu)


def bench(name, labeler, capacity, n_push, n_sample, make_meta, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (16,) + FRAME_SHAPE, dtype=np.uint8)
    mem = SimilarityMemory(capacity, FRAME_SHAPE, np.uint8, labeler)
    t0 = time.perf_counter()
    for k in range(capacity):  # fill first: only steady-state pushes are timed
        mem.push(frames[k % 16], make_meta(k))
    fill_s = time.perf_counter() - t0
    push_t = Timer()
    for k in range(capacity, capacity + n_push):
        f, m = frames[k % 16], make_meta(k)
        with push_t:
            mem.push(f, m)
    sampler = TripletSampler(seed=seed, triplets_per_step=4)
    sample_t = Timer()
    for _ in range(n_sample):
        with sample_t:
            trip = sampler.sample(mem)
            batch = None if trip is None else mem.items(np.concatenate(trip))
        if trip is None:
            raise RuntimeError(f"{name}: memory has no valid anchor; benchmark data is wrong")
    assert batch.shape == (12,) + FRAME_SHAPE
    S = mem.relations
    return {
        "labeler": name,
        "capacity": capacity,
        "fill_s": fill_s,
        "push": push_t.stats(),
        "push_per_step_8_median_ms": 8 * push_t.stats()["median_ms"],
        "sample_4_triplets": sample_t.stats(),
        "positive_pairs": int((S == 1).sum() // 2),
        "negative_pairs": int((S == 0).sum() // 2),
    }


def covis_meta_factory(data: Path, seed: int = 0):
    """Real TartanAir depth maps with poses spread like a room-scale trajectory:
    positions within +-2 m of frame 0 and headings uniform over 360 deg (turns
    about the camera's vertical axis), so overlaps range from none to full."""
    root = data / "tartanair_office2_tiny"
    lines = (root / "pose_left.txt").read_text().strip().splitlines()
    poses = [ned_to_camera_pose(line) for line in lines]
    depths = [np.load(root / "depth_left" / f"{k:06d}_left_depth.npy") for k in range(len(poses))]
    rng = np.random.default_rng(seed)
    base = pose_to_matrix(poses[0])

    def make(k: int) -> FrameMeta:
        yaw = rng.uniform(-math.pi, math.pi)
        c, s = math.cos(yaw), math.sin(yaw)
        turn = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])  # about optical y
        T = base @ turn
        T[:3, 3] += rng.uniform(-2, 2, 3)
        return FrameMeta(id=k, stamp=0.1 * k, env="office2", pose=matrix_to_pose(T), depth=depths[k % len(depths)])

    return make


def bench_covisibility(capacity: int, n_push: int, make_meta) -> dict:
    """Push time into a FULL memory; the memory is filled through load_state_dict
    (1000 labelled pushes would take minutes) with all relations UNKNOWN, which
    does not change the cost of a push (it always relabels a whole row)."""
    lab = CovisibilityLabeler()
    mem = SimilarityMemory(capacity, FRAME_SHAPE, np.uint8, lab)
    sd = mem.state_dict()
    metas = [make_meta(k) for k in range(capacity)]
    sd.update(
        size=np.array(capacity), head=np.array(0), pushes=np.array(capacity),
        items=np.zeros((capacity,) + FRAME_SHAPE, np.uint8),
        relations=np.full((capacity, capacity), -1, np.int8),
        id=np.arange(capacity, dtype=np.uint64), stamp=np.array([m.stamp for m in metas]),
        env=np.array([m.env for m in metas]), pose=np.stack([m.pose for m in metas]),
        index=np.zeros(capacity, np.int64), has_index=np.zeros(capacity, bool),
        depth=np.stack([lab.prepare_depth(m.depth) for m in metas]),
    )
    mem.load_state_dict(sd)
    push_t = Timer()
    frame = np.zeros(FRAME_SHAPE, np.uint8)
    for k in range(capacity, capacity + n_push):
        m = make_meta(k)
        with push_t:
            mem.push(frame, m)
    row = mem.relations[(capacity + n_push - 1) % capacity]
    return {
        "labeler": "CovisibilityLabeler",
        "capacity": capacity,
        "depth_shape": list(lab.depth_shape),
        "push": push_t.stats(),
        "push_per_step_8_median_ms": 8 * push_t.stats()["median_ms"],
        "last_row_pos_neg_unknown": [int((row == 1).sum()), int((row == 0).sum()), int((row == -1).sum())],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_memory",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capacity", type=int, default=1000)
    ap.add_argument("--pushes", type=int, default=2000)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--covisibility", action="store_true", help="also bench CovisibilityLabeler (slow)")
    ap.add_argument("--covis-pushes", type=int, default=30)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--json", type=Path, help="write results here")
    args = ap.parse_args(argv)

    results = [
        bench("PoseLabeler", PoseLabeler(), args.capacity, args.pushes, args.samples,
              lambda k: FrameMeta(id=k, stamp=0.1 * k, env="e", pose=loop_pose(k))),
        bench("FrameOffsetLabeler", FrameOffsetLabeler(), args.capacity, args.pushes, args.samples,
              lambda k: FrameMeta(id=k, stamp=0.1 * k, env="e", index=k)),
    ]
    if args.covisibility:
        results.append(bench_covisibility(args.capacity, args.covis_pushes, covis_meta_factory(args.data)))
    print(f"memory benchmark, M={args.capacity}, items {FRAME_SHAPE} uint8 "
          f"(paper GPU: store 66.5 ms, sample 23.4 ms per step)")
    print(f"{'labeler':<20} {'push med':>9} {'push p99':>9} {'8 push':>8} {'sample med':>11} {'sample p99':>11}"
          "   (wall clock; CPU-time p99 in --json)")
    for r in results:
        if "sample_4_triplets" not in r:
            print(f"{r['labeler']:<20} {r['push']['median_ms']:>8.3f}m {r['push']['p99_ms']:>8.3f}m "
                  f"{r['push_per_step_8_median_ms']:>7.2f}m  (depth {r['depth_shape']}, last row "
                  f"pos/neg/unknown {r['last_row_pos_neg_unknown']})")
            continue
        print(f"{r['labeler']:<20} {r['push']['median_ms']:>8.3f}m {r['push']['p99_ms']:>8.3f}m "
              f"{r['push_per_step_8_median_ms']:>7.2f}m {r['sample_4_triplets']['median_ms']:>10.3f}m "
              f"{r['sample_4_triplets']['p99_ms']:>10.3f}m   (pos pairs {r['positive_pairs']}, "
              f"neg pairs {r['negative_pairs']})")
    if args.json:
        out = {"machine": platform.platform(), "processor": platform.processor(), "python": platform.python_version(),
               "numpy": np.__version__, "results": results}
        write_json(args.json, out, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
