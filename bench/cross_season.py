"""Cross-season place recognition on a frame-aligned route: the node's learner against its frozen start.

Data: ``--data DIR`` holds ``summer/`` and ``winter/`` image folders with the same file names (as
``../shared/data/nordland64``): the same name in both seasons is the same place, neighbouring names
(sorted) are neighbouring places along one route. Any stretch of such a route works, from
:func:`min_frames` frames up.

Split, in sorted file-name order (place index i = position in that order):

- ``--split test`` (the reported run): train on the first half, test on the second half, never
  seen in training;
- ``--split validation`` (for choosing the settings): train on the first 3/4 of the first half and
  evaluate on its last 1/4; the second half is not even read.

Per seed, two descriptors:

- learning: the learner the node builds, ``airloop_ros.pipeline.training.learner_setup.learner_from_params`` of
  ``airloop_ros.settings.validate(node_params(...))`` (node defaults; every override commented
  there), taught the way the node's trainer teaches it: the summer keyframes of the training
  part are pushed as one environment, then the winter ones as the next (the trainer begins an
  environment when a keyframe's is new, which consolidates the previous one), each with a
  ``FrameMeta`` (id, stamp, env, pose), as the trunk features the worker computed
  (``push_features``, store='features'). Each winter keyframe is then tied to its aligned summer
  keyframe with ``memory.mark_positive``, what the node does for a verified loop
  (``engine._on_verified``, ``verification.positive_labels``): the aligned frame stands in for
  the verified tie-in. Poses run along a straight line, ``ROUTE_SPACING_M`` per place, so the
  node's pose labels (positive < 2 m, negative >= 6 m) make frames 3+ places apart negatives of
  the same season; frames 1-2 apart stay unknown (the test counts them as matches), and pairs of
  different seasons stay unknown (``cross_env='unknown'``, the node's) except the marked ties.
  Then ``--steps`` calls of ``learner.step()``: triplet loss and the method's terms, the node's
  SGD step. No loss or loop of this script's own.
- frozen: the same model at its starting weights (snapshot before the first step: the same
  pretrained backbone, the same seeded random MLP head), never trained.

Test: every winter frame of the evaluation part queries the summer frames of that part (cosine
similarity of the L2-normalised descriptors); a query is correct at R@1 when its best summer frame
is within ``TOLERANCE`` = 2 places (``airloop_core.metrics.recall_at_n``, ties counted against it).
Over seeds: the paired difference learning - frozen with its 95 % t-interval
(``airloop_core.metrics.paired.paired_difference``).

Speed: the trunk (normalisation + the first ``model.freeze_stages`` backbone stages, frozen and
seed-independent) runs once per frame for all seeds, as the node's trunk cache does; each seed then
trains and embeds with the trained stages only. The defaults are the settings chosen on the
validation split (docs/results/cross_season/README.md), so this reproduces the reported run:

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.cross_season --data ../shared/data/nordland64 \\
        --seeds 0 1 2 3 4 --json docs/results/cross_season/results.json
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch

from airloop_core.images import ImageDecodeError, decode_compressed
from airloop_core.memory import FrameMeta
from airloop_core.metrics.paired import paired_difference
from airloop_core.metrics.recall_at_n import recall_at_n
from airloop_core.model.embed import embed_trunk_features, trunk_features
from airloop_ros.settings import defaults, validate
from airloop_ros.pipeline.training.learner_setup import learner_from_params
from bench.results import write_json

SEASONS = ("summer", "winter")          # database season, query season
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
TOLERANCE = 2                            # a top-1 within 2 places of the query is correct
ROUTE_SPACING_M = 2.5                    # see the module docstring: 3+ places apart >= 6 m
FRAME_RATE_HZ = 1.0                      # nominal keyframe stamps: one keyframe a second
MIN_EVAL_PLACES = 2 * TOLERANCE + 2      # so that a query can be wrong at all
BATCH = 64                               # frames per trunk / head forward pass

# The settings chosen on the validation split (README); the command's defaults.
# chosen on the validation split, seeds 100-101 (docs/results/cross_season/validation.json): the
# setting whose paired interval excluded zero there with the fewest steps (deeper stages trained)
CHOSEN = {"steps": 800, "lr": 0.01, "margin": 0.1, "triplets": 4, "method": "finetune",
          "freeze_stages": 4}


class DataError(ValueError):
    """DIR does not hold a usable frame-aligned route (the message names the problem)."""


# ---------------------------------------------------------------- data
def _listing(folder: Path) -> list[str]:
    if not folder.is_dir():
        raise DataError(f"missing season folder {folder} (DIR must hold summer/ and winter/ image folders)")
    names = sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
    if not names:
        raise DataError(f"no images ({', '.join(IMAGE_EXTS)}) in season folder {folder}")
    return names


def list_route(root) -> list[str]:
    """The file names shared by both seasons, sorted; DataError when they are not frame-aligned."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"data folder {root} does not exist")
    a, b = (_listing(root / s) for s in SEASONS)
    if a != b:
        only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
        raise DataError(f"file names differ between {SEASONS[0]}/ and {SEASONS[1]}/ in {root} (the seasons "
                        f"must be frame-aligned): {len(only_a)} only in {SEASONS[0]}/"
                        f"{' (first: ' + only_a[0] + ')' if only_a else ''}, {len(only_b)} only in "
                        f"{SEASONS[1]}/{' (first: ' + only_b[0] + ')' if only_b else ''}")
    return a


def split_parts(n: int, split: str) -> tuple[range, range]:
    """(training places, evaluation places) of a route of ``n`` places (module docstring)."""
    half = n // 2
    if split == "test":
        return range(0, half), range(half, n)
    if split == "validation":
        cut = (3 * half) // 4
        return range(0, cut), range(cut, half)
    raise ValueError(f"split must be 'test' or 'validation', got {split!r}")


def min_train_places() -> int:
    # The learner steps only once its memory holds training.min_frames keyframes, both seasons.
    return math.ceil(defaults()["training.min_frames"] / 2)


def min_frames(split: str) -> int:
    """The fewest frames per season ``split`` can use (each part large enough)."""
    n = 1
    while True:
        train, ev = split_parts(n, split)
        if len(train) >= min_train_places() and len(ev) >= MIN_EVAL_PLACES:
            return n
        n += 1


def read_image(path: Path) -> np.ndarray:
    """RGB uint8 (H, W, 3) with the project's one decoder; DataError naming the file otherwise."""
    try:
        return decode_compressed(path.suffix.lstrip("."), path.read_bytes())
    except (ImageDecodeError, OSError) as exc:
        raise DataError(f"unreadable image {path}: {exc}") from None


def load_frames(root, names: list[str], input_hw: tuple[int, int]) -> dict[str, np.ndarray]:
    """Both seasons' frames (n, h, w, 3) uint8 at the model's input size.

    Resized with cv2.INTER_AREA, the rule ``frames_to_tensor`` applies to any other size, so
    the network sees what the node would feed it.
    """
    h, w = input_hw
    out = {}
    for s in SEASONS:
        frames = np.empty((len(names), h, w, 3), np.uint8)
        for k, name in enumerate(names):
            img = read_image(Path(root) / s / name)
            frames[k] = img if img.shape[:2] == (h, w) else cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        out[s] = frames
    return out


# ---------------------------------------------------------------- the node's learner
def node_params(args, seed: int, n_train: int) -> dict:
    """The node's parameters for one seed: shipped defaults except these overrides."""
    return validate({
        "training.seed": seed,
        # Both seasons in the memory at once: the node's default clears it at every new environment,
        # and a tie to a frame no longer stored is dropped (positive_labels_not_stored).
        "training.reset_memory_per_env": False,
        # Every summer keyframe still stored when its winter twin arrives (FIFO; the default 1000
        # holds 500 places of two seasons, the training half has more).
        "training.memory_capacity": max(2, 2 * n_train),
        # What turns the node's verified loops into positive pairs (the tie-in this run stands in for).
        "verification.positive_labels": True,
        # A frozen trunk with its features stored: the node's option for CPUs (steps and embeddings
        # run the trained stages only), the one that fits the budget; chosen on validation.
        "model.freeze_stages": args.freeze_stages,
        "training.store": "features",
        # Chosen on the validation split (README): method, SGD step size, margin, triplets per step.
        "training.method": args.method,
        "training.lr": args.lr,
        "training.margin": args.margin,
        "training.triplets_per_step": args.triplets,
    })


def _pose(place: int) -> np.ndarray:
    return np.array([place * ROUTE_SPACING_M, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def _push(learner, features: np.ndarray, meta: FrameMeta) -> None:
    # The trainer's _drain_pushes: a keyframe of a new environment begins it first.
    if learner.env_name != meta.env or not learner.env_active:
        learner.begin_environment(meta.env)
    learner.push_features(features, meta)


def teach(learner, feats: dict[str, np.ndarray], train: range, steps: int) -> dict:
    """Summer session, winter session with its ties, then ``steps`` learner steps; what happened."""
    n = len(train)
    stamp = 0.0
    for k, place in enumerate(train):
        _push(learner, feats[SEASONS[0]][k], FrameMeta(id=k, stamp=stamp, env=SEASONS[0], pose=_pose(place)))
        stamp += 1.0 / FRAME_RATE_HZ
    ties = 0
    for k, place in enumerate(train):
        # Keyframe ids continue across sessions, as the node's keyframe selector numbers them.
        _push(learner, feats[SEASONS[1]][k], FrameMeta(id=n + k, stamp=stamp, env=SEASONS[1], pose=_pose(place)))
        stamp += 1.0 / FRAME_RATE_HZ
        ties += learner.memory.mark_positive(k, n + k)
    if ties != n:
        raise RuntimeError(f"only {ties} of {n} cross-season ties found both keyframes stored")
    losses = []
    for i in range(steps):
        out = learner.step()
        if out is None:
            raise RuntimeError(f"learner.step() trained nothing at step {i} (memory {len(learner.memory)} "
                               "keyframes, no anchor with a positive and a negative)")
        losses.append(out["triplet"])
    tenth = max(1, len(losses) // 10)
    return {"steps_run": int(learner.version), "memory": len(learner.memory), "ties": ties,
            "environments": list(learner.environments),
            "triplet_first_tenth": float(np.mean(losses[:tenth])) if losses else None,
            "triplet_last_tenth": float(np.mean(losses[-tenth:])) if losses else None}


def _trunk_state(model) -> list[torch.Tensor]:
    return [t for stage in model.stages[: model.freeze_stages] for t in stage.state_dict().values()]


def _weight_change(a, b) -> float:
    """||theta_b - theta_a|| / ||theta_a|| over the parameters after the frozen trunk (the trained ones)."""
    frozen = tuple(f"stages.{i}." for i in range(a.freeze_stages))
    pa = dict(a.named_parameters())
    num = den = 0.0
    for name, p in b.named_parameters():
        if not name.startswith(frozen):
            num += float((p.detach() - pa[name].detach()).pow(2).sum())
            den += float(pa[name].detach().pow(2).sum())
    return math.sqrt(num / den) if den else 0.0


def _descriptors(model, feats: np.ndarray) -> np.ndarray:
    return np.concatenate([embed_trunk_features(model, feats[i:i + BATCH]) for i in range(0, len(feats), BATCH)])


def recall_at_1(queries: np.ndarray, database: np.ndarray) -> float:
    """R@1 of queries against an aligned database (row i of both = place i), TOLERANCE places."""
    idx = np.arange(len(queries))
    gt = np.abs(idx[:, None] - idx[None, :]) <= TOLERANCE
    return float(recall_at_n(queries @ database.T, gt, 1)[1])


# ---------------------------------------------------------------- the run
def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)   # JSON has no NaN (one seed: no interval)


class Route(NamedTuple):
    """A route read and run through the frozen trunk once (what every seed and setting shares)."""

    names: list[str]
    train: range
    ev: range
    feats: dict[str, np.ndarray]       # season -> trunk features of places 0 .. ev.stop - 1
    trunk_state: list[torch.Tensor]    # the frozen stages' tensors the features come from
    key: tuple                         # (data, split, freeze_stages): what the features depend on
    trunk_s: float


def _route_key(args) -> tuple:
    return (str(args.data), args.split, args.freeze_stages)


def prepare(args, log=lambda msg: None) -> Route:
    """Check and read DIR's frames of the split, and compute their trunk features."""
    names = list_route(args.data)
    need = min_frames(args.split)
    if len(names) < need:
        raise DataError(f"too few frames: {len(names)} per season in {args.data}; split {args.split!r} needs at "
                        f"least {need} (training part >= {min_train_places()} places, the learner's "
                        f"training.min_frames keyframes of both seasons; evaluation part >= {MIN_EVAL_PLACES})")
    train, ev = split_parts(len(names), args.split)
    used = names[: ev.stop]   # validation never reads the test half
    p = node_params(args, args.seeds[0], len(train))
    frames = load_frames(args.data, used, (p["model.input_height"], p["model.input_width"]))
    log(f"{len(names)} places per season; train {train.start}-{train.stop - 1}, evaluate {ev.start}-{ev.stop - 1}")
    # The frozen trunk is the pretrained backbone's first stages: the same for every seed (checked in run).
    model = learner_from_params(p).model
    t = time.perf_counter()
    feats = {s: np.concatenate([trunk_features(model, frames[s][i:i + BATCH]) for i in range(0, len(used), BATCH)])
             for s in SEASONS}
    return Route(names, train, ev, feats, _trunk_state(model), _route_key(args), time.perf_counter() - t)


def run(args, route: Route | None = None) -> dict:
    """Every seed of ``args`` on ``route`` (default: ``prepare(args)``); the results dict."""
    t0 = time.perf_counter()
    log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if not args.quiet else (lambda msg: None)
    if route is None:
        route = prepare(args, log)
    elif route.key != _route_key(args):
        raise ValueError(f"route prepared for {route.key}, not for {_route_key(args)}")
    names, train, ev, feats, ref_trunk, trunk_s = (route.names, route.train, route.ev, route.feats,
                                                   route.trunk_state, route.trunk_s)
    p0 = node_params(args, args.seeds[0], len(train))
    tr = {s: feats[s][train.start:train.stop] for s in SEASONS}
    te = {s: feats[s][ev.start:ev.stop] for s in SEASONS}

    rows = []
    for seed in args.seeds:
        ts = time.perf_counter()
        p = node_params(args, seed, len(train))
        learner = learner_from_params(p)
        trunk = _trunk_state(learner.model)
        if len(trunk) != len(ref_trunk) or not all(torch.equal(a, b) for a, b in zip(trunk, ref_trunk)):
            raise RuntimeError(f"seed {seed}: the frozen trunk differs from seed {args.seeds[0]}'s")
        frozen, _ = learner.snapshot_model()
        info = teach(learner, tr, train, args.steps)
        learned, version = learner.snapshot_model()
        train_s = time.perf_counter() - ts
        r_learn = recall_at_1(_descriptors(learned, te[SEASONS[1]]), _descriptors(learned, te[SEASONS[0]]))
        r_frozen = recall_at_1(_descriptors(frozen, te[SEASONS[1]]), _descriptors(frozen, te[SEASONS[0]]))
        row = {"seed": seed, "learning_r1": r_learn, "frozen_r1": r_frozen, "difference": r_learn - r_frozen,
               "model_version": int(version), "weight_change": _weight_change(frozen, learned),
               **info, "train_s": round(train_s, 2), "seed_s": round(time.perf_counter() - ts, 2)}
        rows.append(row)
        log(f"seed {seed}: learning R@1 {r_learn:.4f}, frozen {r_frozen:.4f} "
            f"({row['steps_run']} steps, triplet {row['triplet_first_tenth']} -> {row['triplet_last_tenth']}, "
            f"{row['seed_s']:.0f} s)")

    d = paired_difference([r["learning_r1"] for r in rows], [r["frozen_r1"] for r in rows])
    base = defaults()
    return {
        "summary": {"learning_r1": float(np.mean([r["learning_r1"] for r in rows])),
                    "frozen_r1": float(np.mean([r["frozen_r1"] for r in rows])),
                    "paired": {"mean": _num(d.mean), "low": _num(d.low), "high": _num(d.high), "n": d.n,
                               "excludes_zero": d.excludes_zero}},
        "seeds": rows,
        "args": {"data": str(args.data), "seeds": list(args.seeds), "split": args.split, "steps": args.steps,
                 "lr": args.lr, "margin": args.margin, "triplets": args.triplets, "method": args.method,
                 "freeze_stages": args.freeze_stages, "threads": args.threads, "json": args.json},
        "node_overrides": {k: v for k, v in p0.items() if v != base[k] and k != "training.seed"},
        "data": {"places_per_season": len(names), "train_places": [train.start, train.stop - 1],
                 "eval_places": [ev.start, ev.stop - 1], "train_first_last": [names[train.start], names[train.stop - 1]],
                 "eval_first_last": [names[ev.start], names[ev.stop - 1]], "seasons": {"database": SEASONS[0],
                 "queries": SEASONS[1]}, "tolerance_places": TOLERANCE, "route_spacing_m": ROUTE_SPACING_M},
        "trunk_s": round(trunk_s, 2),
        "wall_s": round(time.perf_counter() - t0, 2),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "torch": torch.__version__, "torch_threads": torch.get_num_threads()},
    }


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m bench.cross_season", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="folder holding summer/ and winter/ image folders")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="training seeds")
    ap.add_argument("--json", default=None, help="write the results here (atomically)")
    ap.add_argument("--split", choices=("test", "validation"), default="test")
    ap.add_argument("--steps", type=int, default=CHOSEN["steps"], help="learner steps per seed")
    ap.add_argument("--lr", type=float, default=CHOSEN["lr"], help="training.lr")
    ap.add_argument("--margin", type=float, default=CHOSEN["margin"], help="training.margin")
    ap.add_argument("--triplets", type=int, default=CHOSEN["triplets"], help="training.triplets_per_step")
    ap.add_argument("--method", default=CHOSEN["method"], help="training.method")
    ap.add_argument("--freeze-stages", type=int, default=CHOSEN["freeze_stages"], help="model.freeze_stages (>= 1)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: leave the other core alone)")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return ap


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    if args.steps < 0:
        raise SystemExit(f"cross_season: error: --steps must be >= 0, got {args.steps}")
    if args.freeze_stages < 1:
        raise SystemExit("cross_season: error: --freeze-stages must be >= 1 (the trunk cache needs a frozen trunk)")
    threads = torch.get_num_threads()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        result = run(args)
    except DataError as exc:
        raise SystemExit(f"cross_season: error: {exc}") from None
    finally:
        torch.set_num_threads(threads)   # a caller's process (a test run) keeps its own setting
    if args.json:
        write_json(args.json, result, indent=2)
    s = result["summary"]
    pd = s["paired"]
    def f(v):
        return "n/a" if v is None else f"{v:+.4f}"
    print(f"learning R@1 {s['learning_r1']:.4f}, frozen R@1 {s['frozen_r1']:.4f}, learning - frozen "
          f"{f(pd['mean'])} [{f(pd['low'])}, {f(pd['high'])}] over {pd['n']} seeds; {result['wall_s']:.0f} s")
    return result


if __name__ == "__main__":
    main()
