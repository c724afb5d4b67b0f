"""Validation probe for ``training.negative_pool``: one session's training replayed offline, pool against pool.

From a kept ``bench.sessions`` work folder (``--keep``, at least three sessions: summer, winter, fog) of
a validation seed: the learner state at the end of session 2 (its memory: what the node gathered during
winter, today's keyframes and the older thumbnails its cross-session loops brought in) is restarted from
the model session 2 started with, and trains ``--steps`` steps (about what a session does) with each pool
size and several sampler seeds. Each model is scored by appearance-only R@1 of session 3's keyframes (fog,
a condition no model trained on) against sessions 1 and 2, and of session 2's against session 1, with the
ground truth re-rendered from the seed. Differences are paired by sampler seed. An offline proxy: the
memory is the session's final one from the first step on.

    .venv/bin/python -m bench.sessions --seeds 61 --frames 400 --sessions meadow_summer meadow_winter \\
        meadow_fog --keep --json /tmp/keep61.json          # prints the work folder it keeps
    .venv/bin/python -m bench.probe_negative_pool --work /tmp/bench_sessions_61_XXXX --seed 61 \\
        --pools 1 8 16 --train-seeds 6
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from airloop_core.memory import TripletSampler
from airloop_core.metrics.paired import paired_difference
from airloop_core.metrics.sessions import cross_session_recall


def main(argv=None) -> int:
    from airloop_ros.pipeline.training.state_file import read_state
    from airloop_ros.replay.bag_replay import PRESET, render_bag
    from bags_tools.synth.world import DEFAULT_START_STAMP
    from bench.sessions import DAY_S, db_keyframes, embed, load_state, node_params

    ap = argparse.ArgumentParser(prog="python -m bench.probe_negative_pool", description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="a bench.sessions --keep folder (3+ sessions)")
    ap.add_argument("--seed", type=int, required=True, help="the world seed of that folder")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--pools", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--train-seeds", type=int, default=4, help="sampler seeds per pool (paired across pools)")
    ap.add_argument("--params-file", default=str(PRESET))
    args = ap.parse_args(argv)
    states = [args.work / f"airloop_learning_s{k}" / "airloop_learning.ckpt" for k in (1, 2, 3)]
    missing = [str(s) for s in states if not s.is_file()]
    if missing:
        ap.error(f"--work lacks the learning node's states of sessions 1-3: {missing}")
    if any(p < 1 for p in args.pools):
        ap.error(f"--pools must be >= 1, got {args.pools}")
    torch.set_num_threads(2)
    p = node_params(args.params_file)
    envs = ["meadow_summer", "meadow_winter", "meadow_fog"]
    with tempfile.TemporaryDirectory() as tmp:
        gts = [render_bag(Path(tmp) / f"s{k}.mcap", args.seed, [e], args.frames,
                          start_stamp=DEFAULT_START_STAMP + k * DAY_S)[0] for k, e in enumerate(envs)]
    gt = {ns: v for g in gts for ns, v in g.items()}
    _, _, db = load_state(states[2], p)
    kfs = db_keyframes(db, gt)
    ids = {k: [kid for kid, ns in kfs if ns in gts[k]] for k in range(3)}
    poses = {k: [gt[ns][1] for kid, ns in kfs if ns in gts[k]] for k in range(3)}
    thumbs = {k: db.thumbnails(ids[k]) for k in range(3)}
    db.close_store()

    def score(model) -> tuple[float, float]:
        d = {k: embed(model, thumbs[k]) for k in range(3)}
        fog = cross_session_recall(d[2], poses[2], np.concatenate([d[0], d[1]]), poses[0] + poses[1], 3, 3.0, 30.0)
        winter = cross_session_recall(d[1], poses[1], d[0], poses[0], 3, 3.0, 30.0)
        return fog["recall_at_1"], winter["recall_at_1"]

    start, _, db1 = load_state(states[0], p)
    db1.close_store()
    print("session 2's starting model: fog R@1 %.3f, winter R@1 %.3f" % score(start), flush=True)
    weights = {k: v.clone() for k, v in start.state_dict().items()}
    res = {}
    for pool in args.pools:
        for ts in range(args.train_seeds):
            st = read_state(str(states[1]), p)
            st.db.close_store()
            lrn = st.learner
            lrn.model.load_state_dict(weights)
            lrn.sampler = TripletSampler(100 + ts, lrn.triplets_per_step, pool)
            lrn.set_negative_pool(pool)
            t0 = time.monotonic()
            done = sum(lrn.step() is not None for _ in range(args.steps))
            res[(pool, ts)] = score(lrn.snapshot_model()[0])
            print(f"pool {pool:>3} sampler seed {ts}: {done} steps in {time.monotonic() - t0:.0f} s, fog R@1 "
                  f"{res[(pool, ts)][0]:.3f}, winter R@1 {res[(pool, ts)][1]:.3f}", flush=True)
    base = args.pools[0]
    for pool in args.pools[1:]:
        for j, name in enumerate(("fog", "winter")):
            d = paired_difference([res[(pool, t)][j] for t in range(args.train_seeds)],
                                  [res[(base, t)][j] for t in range(args.train_seeds)])
            print(f"pool {pool} - pool {base}, {name} R@1: {d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}] (n={d.n})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
