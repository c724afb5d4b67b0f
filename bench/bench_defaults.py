"""The node with its DEFAULT parameters on the project's synthetic world, replayed over DDS at 10 Hz.

    .venv/bin/python -m bench.bench_defaults [--bag /tmp/w] [--seed 7] [--frames-per-env 600]
        [--envs meadow_summer,city] [--rate 1] [--warmup-s 20] [--out /tmp/bench_defaults]
        [-p name:=value ...]   (overrides, to compare against the defaults; none by default)

1. writes the bag with ``airloop-bags synth BAG --seed S --frames-per-env N --envs E`` (if absent);
2. starts ``airloop_node`` with no ``-p`` overrides (in a ROS domain of its own);
3. replays the bag with ``airloop-bags play BAG --rate R`` while recording the candidates and
   ``/diagnostics``; the ground truth is the bag's ``/ground_truth/pose``, read from the file
   (what DDS drops under load must not leave a candidate unchecked);
4. waits until the node is idle, then reports: verified candidates, the share whose
   ``T_match_query`` is within 0.5 m and 5 degrees of the ground truth's (body frames:
   ``relative_pose(gt_match, gt_query)``), unverified candidates, drops by reason (over the whole
   run and after ``--warmup-s`` seconds of replay: the steady state), verification counters and
   times, training steps, and the load average before and after (the machine is shared).

Prints one JSON object (also written to ``OUT/bench_defaults.json``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.results import write_json
from bench.seed_runs import own_ros_domain

VENV_BIN = Path(sys.executable).parent




def read_ground_truth(bag: Path) -> dict[int, np.ndarray]:
    """header stamp (ns) -> [x y z qx qy qz qw] of every /ground_truth/pose message of the bag."""
    from airloop_ros.ros.messages import pose_to_array, stamp_to_ns

    from bags_tools.bag_reader import BagReader
    out = {}
    with BagReader(bag) as r:
        for conn, _t, raw in r.messages(["/ground_truth/pose"]):
            m = r.deserialize(raw, conn.msgtype)
            out[stamp_to_ns(m.header.stamp)] = pose_to_array(m.pose)
    if not out:
        raise ValueError(f"bag {bag} has no /ground_truth/pose messages")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_defaults",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", default="/tmp/w")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--frames-per-env", type=int, default=600)
    ap.add_argument("--envs", default="meadow_summer,city")
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--warmup-s", type=float, default=20.0)
    ap.add_argument("--out", default="/tmp/bench_defaults")
    ap.add_argument("-p", dest="overrides", action="append", default=[], help="node parameter name:=value")
    args = ap.parse_args(argv)
    own_ros_domain()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = Path(args.bag)
    if not bag.exists():
        subprocess.run([str(VENV_BIN / "airloop-bags"), "synth", str(bag), "--seed", str(args.seed),
                        "--frames-per-env", str(args.frames_per_env), "--envs", args.envs], check=True)

    from airloop_msgs.msg import LoopCandidate

    from airloop_core.geometry import pose_error, relative_pose
    from airloop_ros.replay.bag_replay import Replay, diag_status
    from airloop_ros.ros.messages import pose_to_array, stamp_to_ns
    from airloop_ros.ros.qos import CANDIDATE_QOS
    from airloop_ros.testing import RosHarness, wait_for

    load_before = os.getloadavg()
    rp = Replay(out)
    h = None
    cands, gt = [], read_ground_truth(bag)
    lock = threading.Lock()
    try:
        node_cmd = [str(VENV_BIN / "airloop_node")]
        if args.overrides:
            node_cmd += ["--ros-args"] + [a for o in args.overrides for a in ("-p", o)]
        rp.start("node", node_cmd)
        h = RosHarness()
        probe = h.probe("bench_defaults")

        def on_cand(msg):
            with lock:
                cands.append(msg)
        probe.create_subscription(LoopCandidate, "/airloop_node/loop_candidates", on_cand, CANDIDATE_QOS)

        def up():
            rp.check_alive()
            return diag_status(probe, "/airloop_node", "inputs") is not None
        wait_for(up, 300, "node up")
        play = rp.start("play", [str(VENV_BIN / "airloop-bags"), "play", str(bag), "--rate", str(args.rate)])
        t_play = time.monotonic()
        warm = None
        while play.poll() is None:
            rp.check_alive()
            if warm is None and time.monotonic() - t_play >= args.warmup_s:
                warm = dict(diag_status(probe, "/airloop_node", "inputs") or {})
            time.sleep(0.5)
        play_s = time.monotonic() - t_play
        if play.returncode != 0:
            raise RuntimeError(f"player failed ({play.returncode}); see {out / 'play.log'}")
        history = {}

        def idle():
            rp.check_alive()
            s = diag_status(probe, "/airloop_node", "inputs")
            v = diag_status(probe, "/airloop_node", "verification") or {}
            r = diag_status(probe, "/airloop_node", "retrieval")
            if not s or not r:
                return False
            key = (s.get("images"), r.get("keyframes"), v.get("tried"))
            if history.get("k") != key:
                history.update(k=key, t=time.monotonic())
            return s.get("image_queue") == "0" and v.get("queue", "0") == "0" and time.monotonic() - history["t"] > 3
        wait_for(idle, 300, "node idle after the replay")
        inputs = diag_status(probe, "/airloop_node", "inputs") or {}
        ver = diag_status(probe, "/airloop_node", "verification") or {}
        train = diag_status(probe, "/airloop_node", "training") or {}
        ret = diag_status(probe, "/airloop_node", "retrieval") or {}
    finally:
        if h is not None:
            h.close()
        rp.close()
    load_after = os.getloadavg()

    errors, missing_gt = [], 0
    verified = [c for c in cands if c.verified]
    for c in verified:
        q, m = stamp_to_ns(c.query_stamp), stamp_to_ns(c.match_stamp)
        if q not in gt or m not in gt:
            missing_gt += 1
            continue
        errors.append(pose_error(pose_to_array(c.relative_pose_match_query), relative_pose(gt[m], gt[q])))
    e = np.array(errors).reshape(-1, 2)
    within = int(((e[:, 0] <= 0.5) & (e[:, 1] <= 5.0)).sum())
    drops = {k[len("dropped."):]: int(v) for k, v in inputs.items() if k.startswith("dropped.")}
    warm_drops = {k[len("dropped."):]: int(v) for k, v in (warm or {}).items() if k.startswith("dropped.")}
    steady = {k: n - warm_drops.get(k, 0) for k, n in drops.items() if n - warm_drops.get(k, 0)}
    result = {
        "command": " ".join([sys.executable] + sys.argv),
        "node_overrides": args.overrides,
        "bag": str(bag), "play_rate": args.rate, "play_s": round(play_s, 1),
        "images": int(inputs.get("images", 0)), "keyframes": int(ret.get("keyframes", 0)),
        "candidates": len(cands), "verified": len(verified),
        "verified_checked_against_gt": len(errors), "verified_without_gt": missing_gt,
        "within_0.5m_5deg": within, "share_within": within / len(errors) if errors else None,
        "translation_error_m_median_p95_max": [float(np.median(e[:, 0])), float(np.percentile(e[:, 0], 95)),
                                               float(e[:, 0].max())] if errors else None,
        "rotation_error_deg_median_p95_max": [float(np.median(e[:, 1])), float(np.percentile(e[:, 1], 95)),
                                              float(e[:, 1].max())] if errors else None,
        "drops_total": drops, f"drops_after_{args.warmup_s:g}s": steady,
        "verification": ver, "training_steps": train.get("steps"), "model_version": train.get("model_version"),
        "loadavg_before": [round(x, 2) for x in load_before], "loadavg_after": [round(x, 2) for x in load_after],
        "cpus": os.cpu_count(),
    }
    print(write_json(out / "bench_defaults.json", result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
