"""How far behind the model the keyframe database runs with incremental re-embedding, at 10 Hz and 1e5 keyframes.

In-process, with the real parts: a :class:`KeyframeDatabase` of ``--keyframes``
keyframes (thumbnails synthesised: ``--distinct`` synthetic place images at
the model's input size, JPEG-encoded like the node's, reused round-robin; the
initial descriptors are random unit vectors at model version 0), a
:class:`RetrievalState`, and the real :class:`Reembedder` thread. Beside it:

- a worker thread at ``--rate`` Hz doing what the node's worker does per
  keyframe under the retrieval lock (embed with the query model, query top-1,
  add the keyframe with its thumbnail), its per-keyframe time recorded;
- a stand-in trainer publishing a new snapshot (the model's weights nudged)
  every ``--delta / --steps-per-s`` seconds, ``--delta`` versions further
  (``reembed.min_version_delta``: the query model moves at each one).

Sampled every second: keyframes whose descriptor is older than the query
model (``behind``) and the age of the oldest (``max_age``, in model
versions), against the query model and against the newest snapshot.

Also measured: the per-thumbnail re-embedding cost (read from the store, JPEG
decode, forward pass, in batches of ``--batch-size``) of each backbone in
``--cost-backbones`` (default tiny AND efficientnet_lite0 at its default size
and dim), and the lock hold of one slice's descriptor update at this size;
from those the steady-state lag that EfficientNet would give is derived:
a full catch-up takes ``N * cost`` seconds of one core, during which the
model moves ``catch_up_s / snapshot_period_s`` times.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_reembed [--keyframes 100000] [--rate 10]
        [--duration 120] [--steps-per-s 5] [--delta 50] [--batch-size 64] [--json out.json]
"""

from __future__ import annotations

import argparse
import copy
import logging
import platform
import threading
import time
from pathlib import Path

import numpy as np
import torch

from airloop_ros.pipeline.records import Snapshot, embed_snapshot
from airloop_ros.pipeline.reembedder import Reembedder
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.settings import validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.testing import TINY
from airloop_ros.testing.synthetic import place_image
from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot
from bench.results import write_json

BACKBONE_PARAMS = {
    "tiny": {k: TINY[k] for k in ("model.backbone", "model.dim", "model.input_height", "model.input_width")}
    | {"model.weights": ""},
    "efficientnet_lite0": {"model.backbone": "efficientnet_lite0"},  # the node's defaults: dim 1024, 120x160
}


def params_for(backbone: str, extra: dict) -> dict:
    return validate(BACKBONE_PARAMS[backbone] | extra)


def thumbnails(db: KeyframeDatabase, p: dict, n: int) -> list[bytes]:
    size = (p["model.input_height"], p["model.input_width"])
    return [db.make_thumbnail(place_image(i, i % 3, size))[0] for i in range(n)]


def per_thumbnail_cost(backbone: str, batch: int, n: int) -> dict:
    """Seconds per thumbnail to re-embed (store read + decode + forward) with ``backbone``."""
    p = params_for(backbone, {})
    snap = make_snapshot(learner_from_params(p))
    db = KeyframeDatabase(p["model.dim"], True, p["reembed.thumbnail_quality"], True)
    jpegs = thumbnails(db, p, min(n, 64))
    for i in range(n):
        db.add(i, (i + 1) * 10**9, "e", None, "cam", np.eye(p["model.dim"])[0], 0, None, jpegs[i % len(jpegs)])
    ids = db.ids()
    embed_snapshot(snap, db.thumbnails(ids[:batch]))  # warm-up
    t0 = time.perf_counter()
    for i in range(0, n, batch):
        embed_snapshot(snap, db.read_thumbnails(db.thumbnail_refs(ids[i:i + batch])))
    dt = time.perf_counter() - t0
    return {"backbone": backbone, "dim": p["model.dim"], "input": [p["model.input_height"], p["model.input_width"]],
            "thumbnails": n, "batch": batch, "s_per_thumbnail": dt / n}


def slice_update_ms(dim: int, n: int, batch: int, repeats: int = 3) -> dict:
    """Lock hold of one slice's descriptor write (``update_descriptors``) in a database of ``n`` at ``dim``."""
    rng = np.random.default_rng(1)
    db = KeyframeDatabase(dim, True, 90, keep_thumbnails=False)
    for start in range(0, n, 8192):
        vecs = rng.standard_normal((min(8192, n - start), dim)).astype(np.float32)
        for j, v in enumerate(vecs):
            db.add(start + j, (start + j + 1) * 10**8, "e", None, "cam", v, 0, None)
    times = []
    for r in range(repeats):
        ids = db.stalest(batch, r + 1)
        new = rng.standard_normal((len(ids), dim)).astype(np.float32)
        t = time.perf_counter()
        db.update_descriptors(ids, new, r + 1)
        times.append(time.perf_counter() - t)
    return {"dim": dim, "keyframes": n, "batch": batch, "ms": [round(x * 1e3, 1) for x in times]}


def nudged(snap: Snapshot, version: int, rng) -> Snapshot:
    model = copy.deepcopy(snap.model)
    with torch.no_grad():
        for t in model.parameters():
            t.add_(0.01 * torch.from_numpy(rng.standard_normal(tuple(t.shape)).astype(np.float32)))
    return Snapshot(version, model)


def lag_run(args) -> dict:
    p = params_for("tiny", {"reembed.batch_size": args.batch_size, "reembed.min_version_delta": args.delta})
    snap0 = make_snapshot(learner_from_params(p))
    db = KeyframeDatabase(p["model.dim"], True, p["reembed.thumbnail_quality"], True)
    jpegs = thumbnails(db, p, args.distinct)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    vecs = rng.standard_normal((args.keyframes, p["model.dim"])).astype(np.float32)
    for i in range(args.keyframes):
        db.add(i, (i + 1) * 10**8, "e", None, "cam", vecs[i], 0, None, jpegs[i % len(jpegs)])
    build_s = time.perf_counter() - t0
    del vecs
    r = RetrievalState(db, snap0, True)
    stop = threading.Event()
    latest = [snap0]
    pending = threading.Event()  # the worker has a keyframe to do: the re-embedder yields
    holds: list[float] = []
    update = db.update_descriptors

    def timed_update(*a, **k):  # the part of a slice that holds the retrieval lock (inside it)
        t = time.perf_counter()
        out = update(*a, **k)
        holds.append(time.perf_counter() - t)
        return out
    db.update_descriptors = timed_update
    re = Reembedder(p, r, Stats(), logging.getLogger("bench"), embed_snapshot, lambda: latest[0], stop,
                    busy=pending.is_set)
    worker_s: list[float] = []
    late = [0]
    size = (p["model.input_height"], p["model.input_width"])
    frames = [db.make_thumbnail(place_image(1000 + i, 0, size)) for i in range(16)]

    def worker():
        period = 1.0 / args.rate
        nxt = time.monotonic()
        kid = args.keyframes
        while not stop.is_set():
            nxt += period
            pending.set()
            t = time.perf_counter()
            jpeg, seen = frames[kid % len(frames)]
            with r.lock:
                desc = embed_snapshot(r.query, seen[None])[0]
                r.db.query(desc, "e", (kid + 1) * 0.1, 1, -1.0, 20.0, 10)
                r.db.add(kid, (kid + 1) * 10**8, "e", None, "cam", desc, r.query.version, None, jpeg)
            worker_s.append(time.perf_counter() - t)
            pending.clear()
            kid += 1
            wait = nxt - time.monotonic()
            if wait < 0:
                late[0] += 1
                nxt = time.monotonic()
            else:
                stop.wait(wait)

    def trainer():
        period = args.delta / args.steps_per_s
        v = 0
        while not stop.wait(period):
            v += args.delta
            latest[0] = nudged(latest[0], v, rng)
            re.notify()

    samples = []
    threads = [threading.Thread(target=f, daemon=True) for f in (worker, trainer, re.run)]
    t_start = time.monotonic()
    for t in threads:
        t.start()
    while time.monotonic() - t_start < args.duration:
        time.sleep(1.0)
        with r.lock:
            q = r.query.version
            vs_query = db.lag(q)
            vs_newest = db.lag(latest[0].version)
            n = len(db)
        samples.append({"t": round(time.monotonic() - t_start, 1), "keyframes": n, "query_version": q,
                        "newest_version": latest[0].version, "behind_query": vs_query["behind"],
                        "max_age_query": vs_query["max_age"], "behind_newest": vs_newest["behind"],
                        "max_age_newest": vs_newest["max_age"], "mean_age_newest": round(vs_newest["mean_age"], 2)})
    stop.set()
    re.notify()
    for t in threads:
        t.join(30)
    counts = re.stats.counts()
    half = samples[len(samples) // 2:]
    w = np.array(worker_s) * 1e3
    h = np.array(holds) * 1e3
    reembedded = counts.get("reembedded_keyframes", 0)
    return {
        "keyframes_start": args.keyframes, "rate_hz": args.rate, "duration_s": args.duration,
        "snapshot_period_s": args.delta / args.steps_per_s, "delta_versions": args.delta,
        "batch_size": args.batch_size, "build_s": round(build_s, 1),
        "reembedded_keyframes": reembedded, "reembed_rate_per_s": round(reembedded / args.duration, 1),
        "slices": counts.get("reembed_slices", 0), "catch_ups": counts.get("reembeds", 0),
        "slice_lock_ms_p50": round(float(np.percentile(h, 50)), 2) if len(h) else None,
        "slice_lock_ms_max": round(float(h.max()), 2) if len(h) else None,
        "worker_ms_p50": round(float(np.percentile(w, 50)), 2), "worker_ms_p99": round(float(np.percentile(w, 99)), 2),
        "worker_late_ticks": late[0], "worker_keyframes": len(worker_s),
        "second_half": {k: {"mean": round(float(np.mean([s[k] for s in half])), 1),
                            "max": int(max(s[k] for s in half))}
                        for k in ("behind_query", "max_age_query", "behind_newest", "max_age_newest")},
        "last": samples[-1], "samples": samples,
    }


def derived(costs: list[dict], lag: dict, n: int) -> list[dict]:
    """Steady state from the measured per-thumbnail cost: catch-up time and model moves per catch-up."""
    out = []
    for c in costs:
        catch_up = n * c["s_per_thumbnail"]
        moves = catch_up / lag["snapshot_period_s"]
        out.append({"backbone": c["backbone"], "keyframes": n, "catch_up_s_one_core": round(catch_up, 1),
                    "model_moves_per_catch_up": round(moves, 2),
                    "oldest_age_versions_if_moves_keep_coming": int(np.ceil(moves) * lag["delta_versions"])
                    if moves > 1 else lag["delta_versions"]})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_reembed", description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=int, default=100_000)
    ap.add_argument("--distinct", type=int, default=512, help="distinct synthetic thumbnails, reused round-robin")
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--steps-per-s", type=float, default=5.0, help="training steps per second (stand-in)")
    ap.add_argument("--delta", type=int, default=50, help="reembed.min_version_delta (versions per query-model move)")
    ap.add_argument("--batch-size", type=int, default=64, help="reembed.batch_size (keyframes per slice)")
    ap.add_argument("--cost-backbones", default="tiny,efficientnet_lite0")
    ap.add_argument("--cost-thumbnails", type=int, default=256)
    ap.add_argument("--update-dims", default="64,1024", help="dims to time one slice's descriptor write at")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    costs = [per_thumbnail_cost(b, args.batch_size, args.cost_thumbnails) for b in args.cost_backbones.split(",") if b]
    for c in costs:
        print(f"re-embed cost {c['backbone']} (dim {c['dim']}, {c['input'][0]}x{c['input'][1]}): "
              f"{c['s_per_thumbnail'] * 1e3:.2f} ms/thumbnail", flush=True)
    updates = [slice_update_ms(int(d), args.keyframes, args.batch_size) for d in args.update_dims.split(",") if d]
    for u in updates:
        print(f"slice descriptor write at {u['keyframes']} keyframes, dim {u['dim']}, {u['batch']} rows: "
              f"{u['ms']} ms (under the retrieval lock)", flush=True)
    lag = lag_run(args)
    out = {"platform": platform.platform(), "torch_threads": args.threads, "costs": costs, "slice_updates": updates,
           "lag": lag, "derived": derived(costs, lag, args.keyframes)}
    s = lag["second_half"]
    print(f"{lag['keyframes_start']} keyframes + {lag['rate_hz']} Hz for {lag['duration_s']} s, query model moves "
          f"every {lag['snapshot_period_s']} s by {lag['delta_versions']} versions, slices of {lag['batch_size']}:")
    print(f"  re-embedded {lag['reembedded_keyframes']} ({lag['reembed_rate_per_s']}/s) in {lag['slices']} slices; "
          f"slice lock hold p50 {lag['slice_lock_ms_p50']} ms, max {lag['slice_lock_ms_max']} ms")
    print(f"  worker per keyframe p50 {lag['worker_ms_p50']} ms, p99 {lag['worker_ms_p99']} ms, "
          f"late ticks {lag['worker_late_ticks']}/{lag['worker_keyframes']}")
    print(f"  second half: behind the query model mean {s['behind_query']['mean']} max {s['behind_query']['max']} "
          f"(oldest age max {s['max_age_query']['max']} versions); behind the newest snapshot mean "
          f"{s['behind_newest']['mean']} (oldest age max {s['max_age_newest']['max']} versions)")
    for d in out["derived"]:
        print(f"  derived {d['backbone']}: full catch-up {d['catch_up_s_one_core']} s of one core = "
              f"{d['model_moves_per_catch_up']} model moves -> oldest descriptor ~"
              f"{d['oldest_age_versions_if_moves_keep_coming']} versions old")
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
