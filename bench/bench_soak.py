"""Soak: the node at 10 Hz on the synthetic world for an hour; is its RSS flat after warm-up?

Real rclpy (the test harness: an in-process AirLoop node and a probe node on
one executor, this run's own ROS domain). The probe drives a circle of
``--places`` synthetic places (``airloop_ros.testing.synthetic``) at
``--speed`` m/s, publishing odometry and a 60x80 image at ``--rate`` Hz;
the node runs as deployed with the tiny backbone: keyframe spacing
``--keyframe-m`` metres (the node's default), training, incremental
re-embedding, autosave every ``--autosave-s`` seconds into a temporary state
folder (so the keyframe store lives beside the state on disk). The probe's
own records (candidates, diagnostics) are cleared at every sample so they do
not count.

Every ``--sample-s`` seconds: VmRSS of the process, keyframes, database
lag, drops. Reported: RSS at the end of ``--warmup`` seconds and at the
end, their ratio (the target: within 5 %), and the slope after warm-up.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_soak [--duration 3600] [--warmup 300]
        [--rate 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.process_memory import rss_mib
from bench.results import write_json
from bench.seed_runs import own_ros_domain


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_soak", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--warmup", type=float, default=300.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--speed", type=float, default=1.0, help="m/s along the circle")
    ap.add_argument("--places", type=int, default=400, help="places on the circle (one per image step)")
    ap.add_argument("--keyframe-m", type=float, default=1.5)
    ap.add_argument("--autosave-s", type=float, default=120.0)
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    own_ros_domain(keep_set=True)
    from airloop_ros.testing import RosHarness, wait_matched
    from airloop_ros.testing.synthetic import place_image

    folder = Path(tempfile.mkdtemp(prefix="bench_soak_"))
    ros = RosHarness()
    node = ros.airloop("airloop_node", state_path=str(folder / "state.ckpt"), training__enabled=True,
                       reembed__enabled=True, autosave_period_s=args.autosave_s,
                       keyframes__min_distance_m=args.keyframe_m, diagnostics__period_s=args.sample_s,
                       retrieval__exclude_recent_s=30.0, retrieval__exclude_recent_keyframes=10)
    probe = ros.probe()
    wait_matched(node, probe)
    eng = node.engine
    step = args.speed / args.rate
    radius = args.places * step / (2 * math.pi)
    images = {}
    samples = []
    t0 = time.monotonic()
    next_sample = t0
    i = 0
    ns0 = 10**12
    try:
        while True:
            now = time.monotonic()
            if now - t0 >= args.duration:
                break
            k = i % args.places
            visit = i // args.places
            th = 2 * math.pi * k / args.places
            yaw = th + math.pi / 2
            pose = np.array([radius * math.cos(th), radius * math.sin(th), 0.0, 0.0, 0.0,
                             math.sin(yaw / 2), math.cos(yaw / 2)])
            img = images.get((k, visit % 2))
            if img is None:
                img = images[(k, visit % 2)] = place_image(k, visit % 2, (60, 80))
            ns = ns0 + int(i * 1e9 / args.rate)
            probe.odom(ns, pose)
            probe.image(ns, img)
            i += 1
            if now >= next_sample:
                st = eng.status()
                with probe._lock:  # the probe's records are the harness's, not the node's
                    probe.candidates.clear()
                    probe.diagnostics.clear()
                    probe.markers.clear()
                    probe.lio.clear()
                r = eng.retrieval.view()
                samples.append({"t": round(now - t0, 1), "rss_mib": round(rss_mib()[0], 1), "images": i,
                                "keyframes": st["database_size"], "model_version": st["model_version"],
                                "database_behind": r["database_behind"], "database_max_age": r["database_max_age"],
                                "drops": dict(st["drops"]), "image_queue": st["image_queue"]})
                print(json.dumps(samples[-1]), flush=True)
                next_sample += args.sample_s
            delay = t0 + i / args.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    finally:
        ros.close()
        shutil.rmtree(folder, ignore_errors=True)
    after = [s for s in samples if s["t"] >= args.warmup]
    out = {"platform": platform.platform(), "args": {k: (str(v) if isinstance(v, Path) else v)
                                                     for k, v in vars(args).items()}, "samples": samples}
    if len(after) >= 2:
        a, b = after[0], after[-1]
        slope = np.polyfit([s["t"] for s in after], [s["rss_mib"] for s in after], 1)[0] * 3600
        out["result"] = {"rss_after_warmup_mib": a["rss_mib"], "rss_end_mib": b["rss_mib"],
                         "ratio_end_over_warmup": round(b["rss_mib"] / a["rss_mib"], 4),
                         "slope_mib_per_h_after_warmup": round(float(slope), 1),
                         "keyframes_warmup": a["keyframes"], "keyframes_end": b["keyframes"], "images": i,
                         "seconds": round(b["t"], 1), "drops_end": b["drops"]}
        res = out["result"]
        print(f"RSS {res['rss_after_warmup_mib']} MiB at {a['t']} s (warm-up end) -> {res['rss_end_mib']} MiB at "
              f"{b['t']} s: x{res['ratio_end_over_warmup']} (slope {res['slope_mib_per_h_after_warmup']} MiB/h); "
              f"keyframes {a['keyframes']} -> {b['keyframes']}; drops {b['drops']}")
    else:
        print("run shorter than the warm-up: no after-warm-up comparison")
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
