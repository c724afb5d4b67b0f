"""Benchmark one LifelongLearner training step, broken down, per method and backbone.

For every configuration (backbone, freeze_stages, store) and method, the
learner first trains through ``--prev-envs`` environments (so that the
method's terms are active: RMAS has Omega, RKD a teacher, IFGIR* one teacher
per previous environment), then starts a new environment, pushes ``--fill``
frames and times ``--steps`` steps after ``--warmup`` untimed ones. Columns
(medians, ms):

- store: ``push_many`` of 8 frames of 240x320 uint8, per frame (resize to the
  input size, labelling against the stored frames; with store='features'
  also the frozen trunk's forward pass);
- sample: sampling 4 triplets and building the 12-image input tensor;
- fwd+triplet: model forward on the 12 inputs + triplet loss;
- penalty: the method's terms (teachers' forward passes included);
- backward: backward of the total loss;
- importance: hooks before the update (RMAS/MAS/EWC: extra backward);
- update: SGD step + hooks after it;
- step: the whole ``step()``; x finetune: step / finetune's step in the same
  configuration.

Step columns are MEANS over ``--steps`` timed steps (with ``every=k`` only
one step in k pays the importance backward, a median would hide it; keep
``--steps`` a multiple of 4). The methods of a configuration run
round-robin for ``--rounds`` rounds and each keeps its fastest round, which
damps the noise of a shared machine. The JSON also keeps every round's mean
step (``step_rounds``) and, beside the best rounds' ``ratio``, ``ratio_paired``:
the step over finetune's paired round by round (geometric mean and 95 %
interval), printed after the row; many short rounds (``--steps 4 --rounds
12``) pair the methods closest in time. The store column is a median. Where a
term memoises its teacher's outputs, the share of rows served from the memo
(whole run, warm-up included) follows the row: it grows with the steps taken
in the environment (``--warmup``).

Paper Table II (GPU, VGG-19 at 240x320): store 66.5, sample 23.4, triplet
17.8, back-propagation 185.5 ms; AirLoop 292.3, AirLoop w/o RKD 193.1, w/o
RMAS 97.9, IFGIR* 452.9 ms.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_step [--threads 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from airloop_core.learner import LifelongLearner
from airloop_core.memory import FrameMeta, FrameOffsetLabeler
from airloop_core.metrics.paired import paired_difference
from bench.results import write_json

INPUT = (120, 160)
RAW = (240, 320)
METHODS = ["finetune", "rmas", "rkd", "airloop", "ifgir"]
# name -> (method, method_options): the RMAS importance schedule/estimator (default every=4, 'mean')
EXTRAS = {
    "rmas[every=1]": ("rmas", {"rmas": {"every": 1}}),
    "airloop[every=1]": ("airloop", {"rmas": {"every": 1}}),
    "airloop[every=2]": ("airloop", {"rmas": {"every": 2}}),
    "rmas[per_triplet,1]": ("rmas", {"rmas": {"estimator": "per_triplet", "every": 1}}),
}
CONFIGS = {
    "tiny/f0/frames": {"backbone": "tiny", "freeze_stages": 0, "store": "frames"},
    "effnet/f0/frames": {"backbone": "efficientnet_lite0", "freeze_stages": 0, "store": "frames"},
    "effnet/f5/features": {"backbone": "efficientnet_lite0", "freeze_stages": 5, "store": "features"},
    "effnet/f8/features": {"backbone": "efficientnet_lite0", "freeze_stages": 8, "store": "features"},
    # What the node ships for the synthetic world (airloop_ros/config/synthetic.yaml): f8 features with the
    # node's training defaults (BatchNorm frozen, the reference variant, tuned lr/margin).
    "node/f8/features": {"backbone": "efficientnet_lite0", "freeze_stages": 8, "store": "features",
                         "learner": "node"},
    # The preset today (5 frozen stages); and the same in the standard memory layout instead of the
    # channels-last one the model computes in on a CPU (DescriptorNet.channels_last), side by side.
    "node/f5/features": {"backbone": "efficientnet_lite0", "freeze_stages": 5, "store": "features",
                         "learner": "node"},
    "node/f5/features/standard-layout": {"backbone": "efficientnet_lite0", "freeze_stages": 5,
                                         "store": "features", "learner": "node", "channels_last": False},
    # The preset with its hard-negative mining (training.negative_pool 8): what mining adds to a step.
    "node/f5/features/pool8": {"backbone": "efficientnet_lite0", "freeze_stages": 5, "store": "features",
                               "learner": "node", "negative_pool": 8},
}
COLUMNS = ["store", "sample", "forward", "penalty", "backward", "importance", "update", "step"]
HEADERS = ["store", "sample", "fwd+triplet", "penalty", "backward", "importance", "update", "step"]


def node_learner_fields() -> dict:
    """The node's defaults for the learner fields that change how a step computes (airloop_ros.settings)."""
    from airloop_ros.settings import defaults, learner_config

    c = learner_config(defaults())
    return {k: getattr(c, k) for k in ("lr", "momentum", "margin", "variant", "bn_mode")}


def make_frames(n: int, seed: int) -> list[np.ndarray]:
    """Random-texture frames of 20 'places' (positives within a place by index)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(20, RAW[0] // 8, RAW[1] // 8, 3), dtype=np.uint8)
    out = []
    for i in range(n):
        img = np.kron(base[i % 20], np.ones((8, 8, 1), dtype=np.uint8))
        noise = rng.integers(-10, 11, size=img.shape)
        out.append(np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8))
    return out


def push_env(lrn: LifelongLearner, env: str, frames: list[np.ndarray], id0: int) -> list[float]:
    """Push in chunks of 8 (the reference's batch); returns the time per frame of each chunk."""
    times = []
    for s in range(0, len(frames), 8):
        chunk = frames[s:s + 8]
        # index: place * 100 + visit -> FrameOffsetLabeler(4, 5): same place positive
        metas = [FrameMeta(id=id0 + i, stamp=float(i), env=env, index=(i % 20) * 100 + i // 20)
                 for i in range(s, s + len(chunk))]
        t = time.perf_counter()
        lrn.push_many(np.stack(chunk), metas)
        times.append((time.perf_counter() - t) / len(chunk))
    return times


def prepare(cfg: dict, method: str, options: dict, args, frames) -> tuple[LifelongLearner, float]:
    """A learner in its (prev_envs + 1)-th environment, memory filled, warmed up; store ms/frame."""
    model_cfg = {"backbone": cfg["backbone"], "freeze_stages": cfg["freeze_stages"], "input_size": INPUT}
    lrn = LifelongLearner(model_cfg, method=method, labeler=FrameOffsetLabeler(4, 5),
                          memory_capacity=1000, store=cfg["store"], method_options=options, seed=0,
                          negative_pool=cfg.get("negative_pool", 1),
                          **(node_learner_fields() if cfg.get("learner") == "node" else {}))
    lrn.model.channels_last = cfg.get("channels_last", True)   # teachers are copies made later: they follow
    for e in range(args.prev_envs):
        lrn.begin_environment(f"prev{e}")
        push_env(lrn, f"prev{e}", frames[: lrn.min_frames + 8], id0=10_000 * (e + 1))
        for _ in range(2):
            lrn.step()
        lrn.end_environment()
    lrn.begin_environment("now")
    store = push_env(lrn, "now", frames, id0=0)
    for _ in range(args.warmup):
        lrn.step()
    return lrn, 1e3 * float(np.median(store))


def timed_steps(lrn: LifelongLearner, steps: int, fresh: list | None = None, per_step: int = 0) -> dict:
    """Mean ms per column over ``steps`` steps; ``per_step`` of ``fresh`` pushed (untimed) before each step, as
    the node stores keyframes between its steps, so that what a step spends on new items is timed."""
    rows = {k: [] for k in COLUMNS if k != "store"}
    for _ in range(steps):
        if fresh and per_step:
            k = lrn.memory.pushes
            batch = [fresh.pop() for _ in range(min(len(fresh), per_step))]
            lrn.push_many(np.stack(batch), [FrameMeta(id=50_000 + k + i, stamp=1e4 + k + i, env="now",
                                                      index=((k + i) % 20) * 100 + (k + i) // 20)
                                            for i in range(len(batch))])
        if lrn.step() is None:
            raise RuntimeError(f"{lrn.method}: step() returned None; the benchmark memory has no triplets")
        for k in rows:
            rows[k].append(lrn.last_timings[k])
    return {k: 1e3 * float(np.mean(v)) for k, v in rows.items()}


def paired_ratio(steps: list[float], base: list[float]) -> dict:
    """Step time over the base's, paired by round (the two ran minutes apart at most, so a slower
    machine slows both): the geometric mean of the per-round ratios and its 95 % t-interval (on the
    logarithms, :func:`airloop_core.metrics.paired.paired_difference`)."""
    d = paired_difference(np.log(np.asarray(steps, dtype=np.float64)), np.log(np.asarray(base, dtype=np.float64)))
    return {"mean": math.exp(d.mean), "low": math.exp(d.low), "high": math.exp(d.high), "rounds": d.n}


def bench_config(cfg: dict, names: list[str], args, frames) -> dict:
    """Round-robin over the methods, ``--rounds`` times; per method the round with the
    smallest mean step is kept (the least disturbed by other processes)."""
    learners, store, fresh = {}, {}, {}
    for name in names:
        method, options = EXTRAS.get(name, (name, {}))
        learners[name], store[name] = prepare(cfg, method, options, args, frames)
        # the same new frames for every method, enough for every round
        fresh[name] = make_frames(args.push_per_step * args.steps * args.rounds, seed=1)[::-1]
    best: dict[str, dict] = {}
    per_round: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(args.rounds):
        for name in names:
            r = timed_steps(learners[name], args.steps, fresh[name], args.push_per_step)
            per_round[name].append(r["step"])
            if name not in best or r["step"] < best[name]["step"]:
                best[name] = r
    for name in names:
        best[name]["store"] = store[name]
        best[name]["step_rounds"] = per_round[name]
        if "finetune" in per_round:
            best[name]["ratio_paired"] = paired_ratio(per_round[name], per_round["finetune"])
        # Teacher memo (airloop_core.losses.distill), where the code has one: rows served / computed.
        hits = sum(getattr(r, "memo_hits", 0) for r in learners[name].regularizers)
        misses = sum(getattr(r, "memo_misses", 0) for r in learners[name].regularizers)
        if hits or misses:
            best[name]["memo_hit_rate"] = hits / (hits + misses)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_step", description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--methods", nargs="+", default=METHODS + list(EXTRAS),
                    choices=METHODS + list(EXTRAS))
    ap.add_argument("--steps", type=int, default=8, help="timed steps per round")
    ap.add_argument("--rounds", type=int, default=3, help="round-robin repetitions (best kept)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--fill", type=int, default=200, help="frames pushed into the timed environment")
    ap.add_argument("--prev-envs", type=int, default=2, help="environments trained before the timed one")
    ap.add_argument("--push-per-step", type=int, default=0,
                    help="new frames pushed (untimed) before each timed step; the node stores about 2 "
                         "keyframes per owed step (training.steps_per_keyframe 0.5)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.push_per_step < 0:
        ap.error(f"--push-per-step must be >= 0, got {args.push_per_step}")
    torch.set_num_threads(args.threads)
    frames = make_frames(args.fill, seed=0)
    print(f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
          f"{torch.get_num_threads()} thread(s); input {INPUT[0]}x{INPUT[1]}, 4 triplets/step, "
          f"{args.prev_envs} previous environments, {args.fill} frames in memory, "
          f"mean of {args.steps} steps after {args.warmup} warm-up, best of {args.rounds} "
          f"round-robin rounds (ms)")
    results = {}
    for cname in args.configs:
        cfg = CONFIGS[cname]
        extra = f" {node_learner_fields()}" if cfg.get("learner") == "node" else ""
        print(f"\n== {cname}: backbone={cfg['backbone']} freeze_stages={cfg['freeze_stages']} "
              f"store={cfg['store']}{extra}")
        print(f"{'method':<20}" + "".join(f"{h:>12}" for h in HEADERS) + f"{'x finetune':>12}")
        res = bench_config(cfg, args.methods, args, frames)
        base = res.get("finetune", {}).get("step")
        for name in args.methods:
            r = res[name]
            r["ratio"] = r["step"] / base if base else float("nan")
            results[f"{cname}:{name}"] = r
            memo = f"   teacher memo: {r['memo_hit_rate']:.0%} of rows" if "memo_hit_rate" in r else ""
            pr = r.get("ratio_paired")
            paired = (f"   paired by round {pr['mean']:.3f} [{pr['low']:.3f}, {pr['high']:.3f}]"
                      if pr and name != "finetune" and pr["rounds"] > 1 else "")
            print(f"{name:<20}" + "".join(f"{r[k]:>12.2f}" for k in COLUMNS) + f"{r['ratio']:>12.2f}{memo}{paired}",
                  flush=True)
    if args.json:
        write_json(args.json, {"args": {k: str(v) for k, v in vars(args).items()}, "results": results}, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
