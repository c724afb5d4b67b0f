"""Is the procedural world a real learning problem? Retrieval quality per environment.

For every environment (frames of seed ``--seed``) all-vs-all cosine retrieval
is scored against pose ground truth: a pair is a true loop closure when the
cameras are within ``--pos-dist`` metres and ``--pos-yaw`` degrees. Pairs
less than ``--exclude`` frames apart are ignored (both as candidates and as
positives), so only real revisits count, not the previous frame.

Descriptors compared:
- ``raw_pixels``: grey image downsampled to 20x15, mean removed, L2-normalised
  (cosine = normalised cross-correlation of thumbnails);
- ``random_lite0``: DescriptorNet(efficientnet_lite0) with random weights;
- ``pretrained_lite0``: DescriptorNet(efficientnet_lite0) with its ImageNet trunk;
- ``finetuned_lite0`` (``--finetune-env``): the pretrained net after a short
  fine-tune with ``airloop_core.learner.LifelongLearner(method='finetune')``
  on that environment (frames of seed ``--train-seed``, another layout of the
  same environment), showing what training on one environment does to the
  others.

Across conditions: queries of every other environment of the first
environment's place (e.g. winter, night, fog) against the first one's frames
(summer), pose ground truth in the shared world frame, no exclusion: how far
apart the appearances of one place are.

Metrics: recall@1 (fraction of queries with a revisit whose best match is a
true one) and the paper's per-query recall at 100 % precision
(``airloop_core.metrics.recall_at_100p_per_query``, rows without a positive
left out).

    OMP_NUM_THREADS=2 .venv/bin/python -m bench.eval_synth_difficulty [--frames 300] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np
import torch

from airloop_core.groundtruth import same_place
from bags_tools.synth import world
from bags_tools.synth.cli import parse_size
from bench.results import write_json


def environment_frames(seed: int, name: str, n: int, size) -> tuple[np.ndarray, np.ndarray]:
    env = world.SynthEnvironment(seed, name, n, size)
    images = np.stack([env.render(i)[0] for i in range(n)])
    return images, env.poses


def ground_truth(poses: np.ndarray, pos_dist: float, pos_yaw: float, db: np.ndarray | None = None) -> np.ndarray:
    """(n, m) bool: the pose ground-truth rule (airloop_core.groundtruth), planar distance (db: poses)."""
    db = poses if db is None else db
    return same_place(poses[:, None], db[None, :], pos_dist, pos_yaw, planar=True)


def exclusion(n: int, window: int) -> np.ndarray:
    i = np.arange(n)
    return np.abs(i[:, None] - i[None, :]) <= window


def recall_at_1(sim: np.ndarray, gt: np.ndarray, excl: np.ndarray) -> tuple[float, int]:
    s = np.where(excl, -np.inf, sim)
    has = (gt & ~excl).any(1)
    best = s.argmax(1)
    return float(gt[np.arange(len(gt)), best][has].mean()), int(has.sum())


def recall_100p(sim, gt, excl) -> float:
    try:
        from airloop_core.metrics import recall_at_100p_per_query
    except ImportError:
        return float("nan")
    return float(recall_at_100p_per_query(sim, gt, exclude=excl, empty_rows="skip"))


def raw_pixels(images: np.ndarray) -> np.ndarray:
    grey = np.stack([cv2.resize(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), (20, 15), interpolation=cv2.INTER_AREA)
                     for im in images]).reshape(len(images), -1).astype(np.float64)
    grey -= grey.mean(1, keepdims=True)
    return grey / np.maximum(np.linalg.norm(grey, axis=1, keepdims=True), 1e-9)


def net_descriptors(model, images: np.ndarray, size, batch: int = 32) -> np.ndarray:
    from airloop_core.model import frames_to_tensor

    model.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch):
            out.append(model(frames_to_tensor(images[i:i + batch], size)).float().numpy())
    return np.concatenate(out)


def score(desc: np.ndarray, gt: np.ndarray, excl: np.ndarray, db: np.ndarray | None = None) -> dict:
    sim = desc @ (desc if db is None else db).T
    r1, nq = recall_at_1(sim, gt, excl)
    return {"recall@1": round(r1, 3), "recall@100p": round(recall_100p(sim, gt, excl), 3), "queries": nq}


def finetune(env: str, seed: int, n: int, size, epochs: int, lr: float, momentum: float, pos_dist, pos_yaw):
    from airloop_core.learner import LifelongLearner
    from airloop_core.memory.frame_meta import FrameMeta
    from airloop_core.memory.labelers import PoseLabeler

    images, poses = environment_frames(seed, env, n, size)
    labeler = PoseLabeler(pos_dist_m=pos_dist, pos_yaw_deg=pos_yaw, neg_dist_m=3 * pos_dist, neg_yaw_deg=2 * pos_yaw)
    learner = LifelongLearner({"backbone": "efficientnet_lite0", "input_size": tuple(size)}, method="finetune",
                              labeler=labeler, lr=lr, momentum=momentum, seed=0)
    learner.begin_environment(env)
    steps, losses, t0 = 0, [], time.perf_counter()
    for epoch in range(epochs):
        for i in range(0, n, 8):  # the reference schedule: push 8 frames, one step
            idx = range(i, min(i + 8, n))
            if epoch == 0:
                learner.push_many(images[list(idx)], [FrameMeta(id=k, stamp=float(k), env=env, pose=poses[k], index=k)
                                                      for k in idx])
            out = learner.step()
            if out is not None:
                steps += 1
                losses.append(out["triplet"])
    learner.end_environment()
    info = {"env": env, "train_seed": seed, "frames": n, "epochs": epochs, "steps": steps, "lr": lr,
            "momentum": momentum, "seconds": round(time.perf_counter() - t0, 1),
            "triplet_first": round(float(np.mean(losses[:10])), 3) if losses else None,
            "triplet_last": round(float(np.mean(losses[-10:])), 3) if losses else None}
    return learner.model, info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.eval_synth_difficulty",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", type=parse_size, default=(120, 160))
    ap.add_argument("--envs", default=",".join(world.DEFAULT_ENVIRONMENTS))
    ap.add_argument("--pos-dist", type=float, default=2.0)
    ap.add_argument("--pos-yaw", type=float, default=25.0)
    ap.add_argument("--exclude", type=int, default=15, help="ignore pairs fewer than this many frames apart")
    ap.add_argument("--finetune-env", default="meadow_night", help="'' to skip the fine-tuning part")
    ap.add_argument("--train-seed", type=int, default=None, help="default: --seed + 1 (another layout)")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--momentum", type=float, default=0.9)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    from airloop_core.model import build_model

    envs = args.envs.split(",")
    data = {e: environment_frames(args.seed, e, args.frames, args.size) for e in envs}
    torch.manual_seed(0)
    models = {"random_lite0": build_model(backbone="efficientnet_lite0", input_size=args.size, weights=False)}
    torch.manual_seed(0)  # same random head for the pretrained net
    models["pretrained_lite0"] = build_model(backbone="efficientnet_lite0", input_size=args.size)
    report = {"seed": args.seed, "frames": args.frames, "size": list(args.size), "pos_dist_m": args.pos_dist,
              "pos_yaw_deg": args.pos_yaw, "exclude_frames": args.exclude, "results": {}}
    if args.finetune_env:
        model, info = finetune(args.finetune_env, args.seed + 1 if args.train_seed is None else args.train_seed,
                               args.frames, args.size, args.epochs, args.lr, args.momentum,
                               args.pos_dist, args.pos_yaw)
        models["finetuned_lite0"] = model
        report["finetune"] = info
    desc = {}
    for e in envs:
        images, poses = data[e]
        desc[e] = {"raw_pixels": raw_pixels(images)}
        desc[e].update({name: net_descriptors(m, images, args.size) for name, m in models.items()})
        gt = ground_truth(poses, args.pos_dist, args.pos_yaw)
        excl = exclusion(len(poses), args.exclude)
        report["results"][e] = {name: score(d, gt, excl) for name, d in desc[e].items()}
    # Across conditions of one place: queries of one environment against another's frames.
    report["cross"] = {}
    for q in envs:
        for db in envs:
            if q == db or world.ENVIRONMENTS[q].place != world.ENVIRONMENTS[db].place or db != envs[0]:
                continue
            gt = ground_truth(data[q][1], args.pos_dist, args.pos_yaw, data[db][1])
            none = np.zeros_like(gt)
            report["cross"][f"{q}->{db}"] = {name: score(desc[q][name], gt, none, desc[db][name])
                                             for name in desc[q]}
    methods = list(next(iter(report["results"].values())))
    print(f"recall@1 / recall@100p per environment ({args.frames} frames, {args.size[0]}x{args.size[1]}, "
          f"positives <= {args.pos_dist:g} m and {args.pos_yaw:g} deg, pairs < {args.exclude} frames apart ignored)")
    print(f"{'environment':15s}" + "".join(f"{m:>22s}" for m in methods))
    for e, row in report["results"].items():
        print(f"{e:15s}" + "".join(f"{row[m]['recall@1']:>13.3f} / {row[m]['recall@100p']:.3f}" for m in methods))
    if report["cross"]:
        print(f"queries of one condition against the frames of {envs[0]} (same place):")
        for k, row in report["cross"].items():
            print(f"{k:30s}" + "".join(f"{row[m]['recall@1']:>13.3f} / {row[m]['recall@100p']:.3f}" for m in methods))
    if "finetune" in report:
        print("finetune:", json.dumps(report["finetune"]))
    if args.json:
        write_json(args.json, report, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
