"""The lifelong protocol of one (method, seed, memory size) cell (paper Sec. III, V).

The training stream is seen once, in order, one frame at a time: every frame is
pushed into the learner's memory, and ``rate`` training steps are owed per
frame (reference: 1/8, i.e. push 8 frames, then one step on 4 triplets = 12
images). After each environment the model evaluates EVERY environment's test
set (seen and unseen) -> ``R[i][j]`` for both recall forms.

Epochs (``cfg.epochs`` = E, the paper's schedule runs 3 per environment):
after the online pass, E - 1 more passes over the environment's frames in
the same order owe the same steps per frame, but push nothing: the memory
already holds the environment (when M >= its frames), and pushing a frame
again would store a duplicate of it as a new place. So E scales the
training budget, not the data.

Held-out split: ``cfg.evaluate`` picks validation or test
(``cfg.validation``, :mod:`.splits`); ``EnvSplit.test`` holds whichever is
evaluated, and training is identical in both cases.

``joint`` (upper bound, paper Table I): the training frames of all
environments are cut into chunks of 8 consecutive frames, the chunks are
shuffled (seeded) and streamed once through ONE environment (one memory
buffer; frames of different environments are never paired, the memory's
``cross_env='unknown'`` policy); it is evaluated once, at the end, so only
its AP (mean of that final row) is defined.

Timings per training step (Table II): ``store`` is the mean time of one
``learner.push`` (memory store: resize, trunk features, labeler row) times the
frames pushed per step (``1 / rate``); the rest come from the learner's
``last_timings`` (sample, forward = model + triplet loss, penalty = method
terms incl. teachers, backward, importance = hooks before the update, update =
SGD + hooks after); ``whole`` = store + step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import torch

from airloop_core.learner import LifelongLearner
from airloop_core.memory import FrameMeta
from airloop_core.model import frames_to_tensor

from .config import BenchConfig
from .evaluate import evaluate_all_vs_all, evaluate_query_db
from .groundtruth import make_train_labeler, test_ground_truth
from .splits import split_env, split_env_with_validation
from .streams import Source

TIMING_KEYS = ("store", "sample", "forward", "penalty", "backward", "importance", "update", "step", "whole")
JOINT_CHUNK = 8


@dataclass
class EnvSplit:
    name: str
    train: list
    test: list            # query frames
    db: list | None       # None: all-vs-all within ``test``
    gt: np.ndarray        # (Q, Q) or (Q, D) bool
    cross_db: list | None = None        # other environments' test frames (frame-aligned data)
    cross_gt: np.ndarray | None = None  # (Q, D') bool: same place in another environment

    @property
    def has_positive(self) -> bool:
        """Whether evaluation has any positive pair (all-vs-all: off the diagonal)."""
        if self.db is not None:
            return bool(self.gt.any())
        return bool((self.gt & ~np.eye(len(self.gt), dtype=bool)).any())


def prepare(source: Source, cfg: BenchConfig) -> list[EnvSplit]:
    """Split every environment and build its test ground truth."""
    out = []
    for name, recs in source.envs:
        if cfg.max_frames_per_env is not None:
            recs = recs[: cfg.max_frames_per_env]
        if source.label_kind == "explicit":
            if cfg.validation:
                raise ValueError(f"{source.name}: a validation split is not defined for an explicit "
                                 "query/database ground truth (corridor); run without --validation")
            query, gt = source.explicit[name]
            nq = len(query) if cfg.max_frames_per_env is None else min(len(query), cfg.max_frames_per_env)
            out.append(EnvSplit(name, list(recs), list(query[:nq]), list(recs), gt[:nq, :len(recs)]))
            continue
        if cfg.validation:
            train, val, test = split_env_with_validation(recs, cfg.test_fraction, cfg.split_mode, cfg.split_block)
            held = val if cfg.evaluate == "val" else test
        else:
            train, held = split_env(recs, cfg.test_fraction, cfg.split_mode, cfg.split_block)
        out.append(EnvSplit(name, train, held, None, test_ground_truth(source.label_kind, held, cfg.label_cfg)))
    if source.label_kind == "offset" and len(out) > 1 and cfg.cross_eval:
        # Frame-aligned routes (Nordland): the same index is the same place in every
        # environment, so env j's test queries can also be matched against the other
        # environments' test frames (cross-season place recognition).
        for s in out:
            db = [r for o in out if o is not s for r in o.test]
            qi = np.array([r.index for r in s.test])[:, None]
            di = np.array([r.index for r in db])[None, :]
            s.cross_db, s.cross_gt = db, np.abs(qi - di) <= cfg.label_cfg.test_pos_offset
    return out


class _Evaluator:
    """Embeds test sets; with frozen stages their trunk features are computed once and cached."""

    def __init__(self, learner: LifelongLearner, splits: list[EnvSplit], cfg: BenchConfig):
        self.learner, self.splits, self.cfg = learner, splits, cfg
        self._cache: dict[tuple[int, str], torch.Tensor] = {}

    def _features(self, k: int, which: str, records: list) -> torch.Tensor:
        key = (k, which)
        if key not in self._cache:
            model = self.learner.model
            x = frames_to_tensor(np.stack([r.image for r in records]), model.input_size)
            with torch.inference_mode():
                self._cache[key] = torch.cat([model.trunk(x[i:i + 64]) for i in range(0, len(x), 64)])
        return self._cache[key]

    def _embed(self, k: int, which: str, records: list) -> np.ndarray:
        model = self.learner.model
        if model.freeze_stages == 0:
            return self.learner.embed(np.stack([r.image for r in records]))
        f = self._features(k, which, records)
        was = model.training
        model.eval()
        try:
            with torch.inference_mode():
                return torch.cat([model.head(f[i:i + 64]) for i in range(0, len(f), 64)]).numpy()
        finally:
            model.train(was)

    def row(self, with_pr: bool) -> list[dict]:
        res = []
        kw = {"empty_rows": self.cfg.empty_rows, "with_pr": with_pr}
        for k, s in enumerate(self.splits):
            q = self._embed(k, "q", s.test)
            if s.db is None:
                r = evaluate_all_vs_all(q, s.gt, **kw)
            else:
                r = evaluate_query_db(q, self._embed(k, "d", s.db), s.gt, **kw)
            if s.cross_db is not None:
                c = evaluate_query_db(q, self._embed(k, "x", s.cross_db), s.cross_gt, **kw)
                r["cross_per_query"], r["cross_global"] = c["per_query"], c["global_"]
            res.append(r)
        return res


def _joint_stream(splits: list[EnvSplit], seed: int) -> list:
    chunks = [s.train[i:i + JOINT_CHUNK] for s in splits for i in range(0, len(s.train), JOINT_CHUNK)]
    order = np.random.default_rng(seed).permutation(len(chunks))
    return [r for c in order for r in chunks[c]]


def run_cell(splits: list[EnvSplit], label_kind: str, method: str, seed: int, cfg: BenchConfig,
             memory_size: int | None = None, progress=None) -> dict:
    """Train ``method`` through the stream once and evaluate; returns the cell's JSON-able dict.

    ``progress``: optional callable(n_frames) advancing a progress bar.
    """
    t_start = time.perf_counter()
    cfg = cfg.for_method(method)   # the method's own tuned schedule, if it has one
    torch.manual_seed(seed)
    memory_size = cfg.memory_size if memory_size is None else memory_size
    learner = LifelongLearner(cfg.model_cfg(), cfg.learner_config(method, memory_size, seed),
                              labeler=make_train_labeler(label_kind, cfg.label_cfg))
    evaluator = _Evaluator(learner, splits, cfg)
    rate = cfg.rate()
    timings = {k: [] for k in TIMING_KEYS[1:-1]}
    push_s: list[float] = []
    losses: dict[str, list[float]] = {}
    counters = {"frames": 0, "steps": 0, "skipped_steps": 0}
    frame_id = 0

    def flat_params() -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for _, p in learner.model.trainable_named_parameters()]).clone()

    def stream(env_name: str, records: list) -> dict:
        nonlocal frame_id
        learner.begin_environment(env_name)
        theta0 = flat_params()
        pushed_before = counters["frames"]
        credit = Fraction(0)
        env_loss = []
        for r in (r for _ in range(cfg.epochs) for r in records):
            if counters["frames"] < pushed_before + len(records):   # first pass: the online stream
                meta = FrameMeta(id=frame_id, stamp=float(r.stamp), env=r.env, pose=r.pose, index=r.index)
                frame_id += 1
                t0 = time.perf_counter()
                learner.push(r.image, meta)
                push_s.append(time.perf_counter() - t0)
                counters["frames"] += 1
            credit += rate
            while credit >= 1:
                credit -= 1
                out = learner.step()
                if out is None:
                    counters["skipped_steps"] += 1
                    continue
                counters["steps"] += 1
                lt = learner.last_timings
                for k in TIMING_KEYS[1:-1]:
                    timings[k].append(lt[k])
                env_loss.append(out["total"])
                for k, v in out.items():
                    losses.setdefault(k, []).append(v)
            if progress is not None:
                progress(1)
        learner.end_environment()
        # How far training moved the weights in this environment: ||theta_end - theta_0|| / ||theta_0||.
        drift = float(torch.linalg.vector_norm(flat_params() - theta0) / torch.linalg.vector_norm(theta0))
        return {"steps": len(env_loss), "mean_total_loss": float(np.mean(env_loss)) if env_loss else None,
                "relative_weight_change": drift}

    rows, per_env = [], []
    if method == "joint":
        per_env.append({"env": "joint", **stream("joint", _joint_stream(splits, seed))})
        rows.append(evaluator.row(with_pr=True))
    else:
        for i, s in enumerate(splits):
            per_env.append({"env": s.name, **stream(s.name, s.train)})
            rows.append(evaluator.row(with_pr=i == len(splits) - 1))

    t_ms = {k: (float(np.mean(v)) * 1e3 if v else None) for k, v in timings.items()}
    t_ms["store"] = float(np.mean(push_s)) * 1e3 / float(rate) if push_s else None
    t_ms["whole"] = t_ms["store"] + t_ms["step"] if t_ms["step"] is not None else None
    t_ms["push_per_frame"] = float(np.mean(push_s)) * 1e3 if push_s else None

    def matrix(key: str) -> list[list]:
        return [[cell[key] for cell in row] for row in rows]

    R = {"per_query": matrix("per_query"), "global": matrix("global_")}
    if splits and splits[0].cross_db is not None:
        R["cross_per_query"], R["cross_global"] = matrix("cross_per_query"), matrix("cross_global")
    return {
        "method": method, "seed": int(seed), "memory_size": int(memory_size),
        "envs": [s.name for s in splits], "joint": method == "joint",
        "R": R,
        "recall_at_1": matrix("recall_at_1"),
        "test_sizes": [{"env": s.name, "n_queries": rows[0][k]["n_queries"], "n_db": rows[0][k]["n_db"],
                        "n_positive_pairs": rows[0][k]["n_positive_pairs"],
                        "n_queries_with_positive": rows[0][k]["n_queries_with_positive"],
                        "n_train": len(s.train)} for k, s in enumerate(splits)],
        "pr_final": {s.name: rows[-1][k]["pr"] for k, s in enumerate(splits)},
        "per_env": per_env,
        "counters": counters,
        "timings_ms": t_ms,
        "loss_means": {k: float(np.mean(v)) for k, v in losses.items()},
        "lambdas": cfg.method_lambdas(method),
        "wall_s": time.perf_counter() - t_start,
    }
