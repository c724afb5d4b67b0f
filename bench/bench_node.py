"""Benchmark the loop-closure node: latency with training running (or off: ``--frozen``), training rate, RSS at 10k
keyframes.

Part 1, over DDS (real rclpy, in-process node + probe node on this run's own
ROS domain): the probe publishes 240x320 rgb8 images + odometry at ``--rate``
Hz along a looping route; every keyframe (one per image) is queried with the
similarity threshold off, so each one after the exclusion window yields a
candidate. Reported:

- keyframe-to-candidate latency, p50/p99, two ways: ``dds`` = probe publish ->
  candidate received by the probe (decode, queue, pose wait, embedding,
  query, publication and both DDS hops), and ``engine`` = frame enqueued ->
  candidate ready inside the node; both also restricted to candidates made
  while training was running (after the first training step);
- training steps/s measured in place (steps done / seconds since the first
  step) and the learner's last step breakdown.

Part 3 (``bench_reembed_effect``), in-process: retrieval quality on the synthetic world with
re-embedding on / off and without learning (see that function).

Part 2, in-process WITHOUT DDS (the Engine the node wraps, fed directly by
``submit_pose``/``submit_image``, one frame at a time so nothing is dropped):
RSS (VmRSS) after ``--rss-keyframes`` keyframes, sampled every 1000, plus the
database's own share (thumbnails, descriptors). Training and re-embedding run
as in the node. The backbone is ``--rss-backbone`` (default tiny: embedding
10k frames with efficientnet_lite0 takes ~6 min of one CPU core; RSS is
dominated by the database and the memory, which do not depend on the backbone
at a fixed descriptor dim and input size; pass efficientnet_lite0 to measure it).

Run the parts as separate processes (``--skip-rss`` / ``--skip-dds``) for a clean RSS:
part 1 leaves its own allocations in the process.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_node [--json out.json]
        [--backbone efficientnet_lite0] [--rate 2] [--places 20] [--laps 4]
        [--rss-keyframes 10000] [--rss-backbone tiny] [--threads 1] [--skip-dds] [--skip-rss]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time

import numpy as np

from airloop_ros.ros.messages import stamp_to_ns
from bench.process_memory import rss_mib
from bench.results import write_json
from bench.seed_runs import own_ros_domain


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) * 1000.0 if len(xs) else float("nan")


def bench_dds(args) -> dict:
    own_ros_domain(keep_set=True)
    from airloop_ros.testing import RosHarness, circle_route, place_image, wait_for

    route = circle_route(args.places, args.laps, step_m=1.0, dt_s=1.0 / args.rate, t0_s=1000.0)
    images = {}
    for _, _, k, v in route:
        images.setdefault((k, v), place_image(k, v, (240, 320)))
    engine_lat: list[tuple[float, float]] = []  # (monotonic time, latency)
    first_step = [None]

    def hook(engine):
        inner = engine.on_candidate

        def record(c):
            engine_lat.append((time.monotonic(), c.latency_s))
            inner(c)
        engine.on_candidate = record
        step = engine.learner.step

        def timed_step():
            out = step()
            if out is not None and first_step[0] is None:
                first_step[0] = time.monotonic()
            return out
        engine.learner.step = timed_step

    h = RosHarness()
    try:
        node = h.airloop(
            engine_hook=hook, model__backbone=args.backbone, model__dim=1024, model__input_height=120,
            model__input_width=160, training__enabled=not args.frozen, training__min_frames=32,
            retrieval__min_similarity=-1.0, retrieval__exclude_recent_s=2.0, retrieval__exclude_recent_keyframes=3,
            odom__wait_s=0.5, torch_threads=args.threads, image__queue_size=8, diagnostics__period_s=1.0,
            labels__pos_dist_m=1.5, labels__neg_dist_m=4.0)
        probe = h.probe()
        recv: dict[int, float] = {}
        sent: dict[int, float] = {}
        lock = threading.Lock()
        from airloop_msgs.msg import LoopCandidate

        from airloop_ros.ros.qos import CANDIDATE_QOS

        def on_cand(msg):
            with lock:
                recv[stamp_to_ns(msg.header.stamp)] = time.monotonic()
        probe.create_subscription(LoopCandidate, "/airloop_node/loop_candidates", on_cand, CANDIDATE_QOS)
        wait_for(lambda: node.count_publishers("/camera/image_raw") > 0 and
                 probe.count_subscribers("/airloop_node/loop_candidates") >= 1, 30, "discovery")
        eng = node.engine
        period = 1.0 / args.rate
        t_start = time.monotonic()
        for i, (stamp, pose, k, v) in enumerate(route):
            due = t_start + i * period
            time.sleep(max(0.0, due - time.monotonic()))  # publishing at a fixed rate (a bench, not a test)
            ns = int(round(stamp * 1e9))
            probe.odom(ns, pose)
            sent[ns] = time.monotonic()
            probe.image(ns, images[(k, v)])
        wait_for(lambda: eng.stats.counts().get("keyframes", 0) + sum(eng.stats.drops().values()) >= len(route),
                 120, "all frames processed")
        n_cand = eng.stats.counts().get("candidates", 0)
        wait_for(lambda: len(recv) >= n_cand, 30, "candidates received")
        t_end = time.monotonic()
        counts = eng.stats.counts()
        steps = counts.get("train_steps", 0)
        with lock:
            dds = [(sent[s], recv[s] - sent[s]) for s in recv if s in sent]
        fs = first_step[0]
        train_s = (t_end - fs) if fs else 0.0
        out = {
            "backbone": args.backbone, "input": [120, 160], "rate_hz": args.rate, "frames": len(route),
            "training": not args.frozen,
            "keyframes": counts.get("keyframes", 0), "candidates": n_cand, "drops": eng.stats.drops(),
            "latency_dds_ms": {"p50": pct([d for _, d in dds], 50), "p99": pct([d for _, d in dds], 99),
                               "n": len(dds)},
            "latency_engine_ms": {"p50": pct([d for _, d in engine_lat], 50),
                                  "p99": pct([d for _, d in engine_lat], 99), "n": len(engine_lat)},
            "training_steps": steps,
            "training_steps_per_s": steps / train_s if train_s > 0 else 0.0,
            "last_step_breakdown_ms": {k: v * 1000 for k, v in eng.learner.last_timings.items()},
        }
        if fs:
            dd = [d for t, d in dds if t >= fs]
            de = [d for t, d in engine_lat if t >= fs]
            out["latency_dds_ms_while_training"] = {"p50": pct(dd, 50), "p99": pct(dd, 99), "n": len(dd)}
            out["latency_engine_ms_while_training"] = {"p50": pct(de, 50), "p99": pct(de, 99), "n": len(de)}
        return out
    finally:
        h.close()


def bench_rss(args) -> dict:
    from airloop_ros.pipeline.engine import Engine
    from airloop_ros.testing import place_image, wait_for

    params = {
        "model.backbone": args.rss_backbone, "model.dim": 1024, "model.input_height": 120,
        "model.input_width": 160, "training.enabled": True, "torch_threads": args.threads,
        "keyframes.min_distance_m": 0.5, "keyframes.max_interval_s": 0.0, "odom.wait_s": 0.5,
        "labels.pos_dist_m": 1.5, "labels.neg_dist_m": 4.0, "autosave_period_s": 0.0,
    }
    eng = Engine(params)
    eng.start()
    # 250 distinct place images reused (cheap to make), on a 1 km loop driven 10 times.
    palette = [place_image(k, 0, (240, 320)) for k in range(250)]
    n = args.rss_keyframes
    radius = 1000.0 / (2 * np.pi)
    samples = []
    rss0, _ = rss_mib()
    t0 = time.monotonic()
    try:
        for i in range(n):
            th = 2 * np.pi * (i % 1000) / 1000.0
            yaw = th + np.pi / 2
            pose = np.array([radius * np.cos(th), radius * np.sin(th), 0, 0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
            ns = (1000 + i) * 10**9
            eng.submit_pose(ns, pose)
            eng.submit_image(ns, "cam", palette[i % 250])
            wait_for(lambda: len(eng._frames) == 0, 60, "worker")
            if (i + 1) % 1000 == 0:
                wait_for(lambda: len(eng.db) == i + 1, 60, "keyframe")
                r, hwm = rss_mib()
                samples.append({"keyframes": i + 1, "rss_mb": round(r, 1), "hwm_mb": round(hwm, 1),
                                "elapsed_s": round(time.monotonic() - t0, 1)})
                print(f"  {i + 1} keyframes: RSS {r:.0f} MiB", file=sys.stderr, flush=True)
        st = eng.status()
    finally:
        eng.stop(final_save=False)
    rss, hwm = rss_mib()
    return {
        "backbone": args.rss_backbone, "dim": 1024, "input": [120, 160], "fed": "in-process, no DDS",
        "keyframes": st["database_size"], "rss_start_mb": round(rss0, 1), "rss_end_mb": round(rss, 1),
        "hwm_mb": round(hwm, 1), "rss_per_keyframe_kb": round((rss - rss0) * 1024 / max(1, n), 2),
        "thumbnail_mb": round(st["thumbnail_bytes"] / 2**20, 1),
        "descriptor_mb": round(st["database_size"] * 1024 * 4 / 2**20, 1),
        "memory_fill": st["memory_fill"], "training_steps": st["counts"].get("train_steps", 0),
        "reembeds": st["counts"].get("reembeds", 0), "last_reembed_s": st["values"].get("last_reembed_s"),
        "drops": st["drops"], "samples": samples, "seconds": round(time.monotonic() - t0, 1),
    }


def bench_reembed_effect(args) -> dict:
    """Retrieval quality with re-embedding on / off (and without learning), same frames, same training.

    The synthetic world's frames go straight into the Engine (no DDS). Training
    runs in lockstep with the stream -- exactly one step attempt after each
    keyframe -- so the runs with and without re-embedding train identically
    and differ only in how the database follows the model. Every keyframe
    publishes its best match; ``airloop_ros.replay.scoring.evaluate`` scores them.
    """
    from airloop_ros.pipeline.engine import Engine
    from airloop_ros.replay.bag_replay import Match
    from airloop_ros.replay.scoring import EXCLUDE_N, EXCLUDE_S, GT_DIST_M, GT_YAW_DEG, evaluate
    from airloop_ros.testing import wait_for
    from bags_tools.synth import world

    envs = args.effect_envs.split(",")
    # 2 Hz stamps: a lap spans enough time for the exclusion window (10 s) to leave revisits
    frames = list(world.generate(0, envs, args.effect_frames, size=(120, 160), rate_hz=2.0))
    base = {
        "model.backbone": args.effect_backbone, "model.freeze_stages": args.effect_freeze,
        "training.store": "features" if args.effect_freeze else "frames", "training.min_frames": 24,
        "training.snapshot_every_steps": 5, "reembed.min_version_delta": args.effect_delta,
        "retrieval.min_similarity": -1.0, "retrieval.exclude_recent_s": EXCLUDE_S,
        "retrieval.exclude_recent_keyframes": EXCLUDE_N, "keyframes.min_distance_m": 1.0,
        "keyframes.min_rotation_deg": 20.0, "keyframes.max_interval_s": 0.0, "labels.pos_dist_m": 2.0,
        "labels.neg_dist_m": 8.0, "labels.neg_yaw_deg": 60.0, "autosave_period_s": 0.0,
        "torch_threads": args.threads, "odom.wait_s": 0.5, "image.queue_size": 64,
    }
    runs = {"learning+reembed": {"training.enabled": True, "reembed.enabled": True},
            "learning, no reembed": {"training.enabled": True, "reembed.enabled": False},
            "no learning": {"training.enabled": False, "reembed.enabled": False}}
    out = {"backbone": args.effect_backbone, "freeze_stages": args.effect_freeze, "envs": envs,
           "frames_per_env": args.effect_frames, "threshold": args.effect_threshold,
           "reembed_min_version_delta": args.effect_delta}
    for name, extra in runs.items():
        t0 = time.monotonic()
        cands = []
        eng = Engine(base | extra, on_candidate=cands.append)
        tokens, done = threading.Semaphore(0), threading.Semaphore(0)
        step = eng.learner.step

        def gated(step=step, tokens=tokens, done=done):
            if not tokens.acquire(timeout=0.05):
                return None
            try:
                return step()
            finally:
                done.release()
        eng.learner.step = gated
        eng.start()
        try:
            env = None
            for r in frames:
                if r.env != env:
                    eng.begin_environment(r.env)
                    env = r.env
                ns = int(round(r.stamp * 1e9))
                c0 = eng.stats.counts()
                eng.submit_pose(ns, r.pose)
                eng.submit_image(ns, "camera", r.image)
                wait_for(lambda: eng.stats.counts().get("frames_processed", 0) > c0.get("frames_processed", 0), 60,
                         "frame processed")
                new_kf = eng.stats.counts().get("keyframes", 0) > c0.get("keyframes", 0)
                if extra["training.enabled"] and new_kf:
                    wait_for(lambda: eng.stats.counts().get("memory_pushes", 0) > c0.get("memory_pushes", 0), 60,
                             "keyframe in the memory")
                    tokens.release()  # exactly one training step attempt per keyframe
                    with eng._wake:
                        eng._wake.notify_all()
                    done.acquire(timeout=120)
            if extra["reembed.enabled"]:
                # let a pending re-embed finish so the last queries are not cut short
                wait_for(lambda: eng.status()["database_version"] == eng.status()["query_model_version"], 300,
                         "re-embed")
            st = eng.status()
            with eng._db_lock:
                kfs = [(eng.db.record(i).stamp_ns, eng.db.record(i).env, eng.db.record(i).pose) for i in eng.db.ids()]
        finally:
            eng.stop(final_save=False)
        matches = [Match(c.query_stamp_ns, c.match_stamp_ns, c.similarity) for c in cands]
        res = evaluate(kfs, matches, args.effect_threshold, GT_DIST_M, GT_YAW_DEG, EXCLUDE_S, EXCLUDE_N)
        out[name] = {"per_env": res, "model_version": st["model_version"], "reembeds": st["counts"].get("reembeds", 0),
                     "candidates": len(cands), "seconds": round(time.monotonic() - t0, 1)}
        print(f"  {name}: " + ", ".join(f"{e} R@100P {v['r_at_100p']:.2f} P {v['precision']:.2f} R {v['recall']:.2f}"
                                        for e, v in res.items()), file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_node", description=__doc__.split("\n\n")[0])
    ap.add_argument("--backbone", default="efficientnet_lite0")
    ap.add_argument("--rate", type=float, default=2.0, help="image rate of the DDS part (Hz)")
    ap.add_argument("--places", type=int, default=20)
    ap.add_argument("--laps", type=float, default=4.0)
    ap.add_argument("--rss-keyframes", type=int, default=10000)
    ap.add_argument("--rss-backbone", default="tiny")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (torch_threads parameter)")
    ap.add_argument("--frozen", action="store_true",
                    help="the DDS part with training off (a frozen node: its latency alone)")
    ap.add_argument("--skip-dds", action="store_true")
    ap.add_argument("--skip-rss", action="store_true")
    ap.add_argument("--skip-effect", action="store_true")
    ap.add_argument("--effect-envs", default="meadow_summer,meadow_winter")
    ap.add_argument("--effect-frames", type=int, default=120, help="frames per environment (part 3)")
    ap.add_argument("--effect-backbone", default="efficientnet_lite0")
    ap.add_argument("--effect-freeze", type=int, default=5)
    ap.add_argument("--effect-delta", type=int, default=10, help="reembed.min_version_delta (part 3)")
    ap.add_argument("--effect-threshold", type=float, default=0.9)
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    import torch
    res = {"machine": {"python": platform.python_version(), "torch": torch.__version__,
                       "cpus": os.cpu_count(), "torch_threads": args.threads,
                       "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}}
    if not args.skip_dds:
        print("part 1: node over DDS ...", file=sys.stderr, flush=True)
        res["dds"] = bench_dds(args)
        print(json.dumps(res["dds"]), file=sys.stderr, flush=True)
    if not args.skip_rss:
        print("part 2: RSS, in-process ...", file=sys.stderr, flush=True)
        res["rss"] = bench_rss(args)
        print(json.dumps({k: v for k, v in res["rss"].items() if k != "samples"}), file=sys.stderr, flush=True)
    if not args.skip_effect:
        print("part 3: effect of re-embedding, in-process ...", file=sys.stderr, flush=True)
        res["reembed_effect"] = bench_reembed_effect(args)
    print(json.dumps(res, indent=2))
    if args.json:
        write_json(args.json, res, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
