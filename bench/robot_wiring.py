"""Issue 28: the synthetic world replayed the ways real robots deliver it, each against the node's defaults.

One world seed, one environment, replayed over DDS at its real rate (10 Hz, /clock) through one node
with the shipped synthetic preset (``airloop_ros/config/synthetic.yaml``, what ``make demo`` runs,
learning on) and its pose-graph backend (``airloop_ros.replay.bag_replay.run_replay``), once per variant:

- ``reliable``: the bag as written (reliable publishers, odometry on time, depth with its image);
- ``best_effort``: every data topic published best effort (``airloop-bags play --best-effort``);
- ``odom_late_<s>``: odometry delivered ``s`` seconds after its image (a relay in this process holds
  each ``/odom`` message that long and republishes it on ``/odom_late``, header untouched; the
  node reads ``/odom_late``), as a VIO front end's output arrives;
- ``depth_30ms``: depth stamped 30 ms after its colour image (unsynchronised RGB-D; the relay adds
  30 ms to each depth header stamp, ``/depth_late``);
- ``no_tf``: the node ignores ``/tf_static`` (``extrinsics.from_tf:=false``): the camera mount is
  the parameter's default, as before the node read tf.

Per variant: ``images`` (received by the node), ``frames_without_pose``, ``odom_messages`` (received), ``odom_lag_s`` (the node's
measured lag), ``keyframes``, ``verified`` candidates, ``correct`` (true loops by the ground-truth
rule of ``scoring.evaluate_verified``), their pose error ``t_median_m`` / ``t_p95_m`` against the
ground truth's base_link poses, ``candidate_frames`` (the candidates' ``header.frame_id`` values),
``tf_messages`` / ``tf_rate_hz`` (the backend's ``/tf`` broadcasts the probe received, and their
rate over the replay), ``tf_frames`` (parent -> child), ``depth_unmatched`` (the node's count),
``wall_s``. Every run happens in a ROS domain of its own; every process started is stopped; work
folders are removed unless ``--keep``.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.robot_wiring --seed 97 --json OUT [--frames 375]
        [--env city] [--variants reliable best_effort ...] [--keep]
"""

from __future__ import annotations

import argparse
import heapq
import json
import threading
import time
from pathlib import Path

from airloop_ros.replay.bag_replay import NODES, render_bag, run_replay
from airloop_ros.replay.scoring import GT_DIST_M, GT_YAW_DEG, evaluate_verified
from airloop_ros.ros.messages import stamp_to_ns
from bench.results import jsonable, write_json
from bench.seed_runs import own_ros_domain, work_folder

NODE = NODES[0]
VARIANTS = ("reliable", "best_effort", "odom_late_0.25", "odom_late_0.4", "odom_late_0.5", "depth_30ms", "no_tf")


class DelayRelay:
    """Republishes ``src`` on ``dst`` after ``delay_s`` (wall), optionally shifting the header stamp."""

    def __init__(self, probe, msg_type, src: str, dst: str, qos, delay_s: float = 0.0, stamp_shift_ns: int = 0):
        self.pub = probe.create_publisher(msg_type, dst, qos)
        self.delay, self.shift = delay_s, stamp_shift_ns
        self._heap: list = []
        self._n = 0
        self._cv = threading.Condition()
        self._stop = False
        probe.create_subscription(msg_type, src, self._take, qos)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _take(self, msg) -> None:
        if self.shift:
            ns = stamp_to_ns(msg.header.stamp) + self.shift
            msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 10**9, ns % 10**9
        with self._cv:
            self._n += 1
            heapq.heappush(self._heap, (time.monotonic() + self.delay, self._n, msg))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cv.wait(timeout=0.005 if self._heap else 0.1)
                if self._stop:
                    return
                _, _, msg = heapq.heappop(self._heap)
            self.pub.publish(msg)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(2.0)


def run_variant(work: Path, bag: Path, gt: dict, variant: str, n_images: int, log=print) -> dict:
    from nav_msgs.msg import Odometry
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from tf2_msgs.msg import TFMessage

    extra, backend, play_args, relays, tf_seen, frames = {}, {}, (), [], [], set()
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
    if variant == "best_effort":
        play_args = ("--best-effort",)
    elif variant.startswith("odom_late_"):
        # the backend reads the late odometry too: then the relay is /odom's one reader, and the player
        # (which waits for one reader per topic) cannot start before the relay hears it
        extra["odom.topic"] = backend["odom.topic"] = "/odom_late"
    elif variant == "depth_30ms":
        extra["depth.topic"] = "/depth_late"
    elif variant == "no_tf":
        extra["extrinsics.from_tf"] = False
    elif variant != "reliable":
        raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")

    def relay(probe):
        if variant.startswith("odom_late_"):
            relays.append(DelayRelay(probe, Odometry, "/odom", "/odom_late", qos,
                                     delay_s=float(variant.rsplit("_", 1)[1])))
        if variant == "depth_30ms":
            relays.append(DelayRelay(probe, Image, "/camera/depth/image_raw", "/depth_late", qos,
                                     stamp_shift_ns=30_000_000))
        from airloop_ros.testing import wait_for
        for r in relays:   # matched with the node's reader before the bag starts: nothing lost to discovery
            wait_for(lambda r=r: r.pub.get_subscription_count() >= 1, 120, "the node's reader of a relayed topic")
        probe.create_subscription(TFMessage, "/tf", lambda m: tf_seen.append(
            (time.monotonic(), [(t.header.frame_id, t.child_frame_id) for t in m.transforms])), qos)

    def on_candidate(name, msg):
        frames.add(msg.header.frame_id)

    t0 = time.monotonic()
    try:
        res = run_replay(work, bag, {NODE: True}, n_images=n_images, node_extra=extra, backend_extra=backend, relay=relay,
                         on_candidate=on_candidate, play_args=play_args, log=log)
    finally:
        for r in relays:
            r.close()
    inputs = res.inputs[NODE]
    per = evaluate_verified(res.matches[NODE], gt, GT_DIST_M, GT_YAW_DEG)
    one = next(iter(per.values()), None)   # one environment: its verified candidates
    rate = None
    if len(tf_seen) > 1:
        rate = (len(tf_seen) - 1) / (tf_seen[-1][0] - tf_seen[0][0])
    return {
        "images": int(inputs.get("images", 0)),
        "frames_without_pose": int(inputs.get("frames_without_pose", 0)),
        "odom_messages": int(inputs.get("odom_messages", 0)),
        "odom_lag_s": float(inputs.get("odom_lag_s", "nan")),
        "keyframes": len(res.keyframes[NODE]),
        "verified": sum(d["verified"] for d in per.values()),
        "correct": sum(d["correct"] for d in per.values()),
        "t_median_m": one["t_median"] if one else None,
        "t_p95_m": one["t_p95"] if one else None,
        "candidate_frames": sorted(frames),
        "tf_messages": len(tf_seen),
        "tf_rate_hz": rate,
        "tf_frames": sorted({f"{a} -> {b}" for _, edges in tf_seen for a, b in edges}),
        "depth_unmatched": int(inputs.get("dropped.depth_unmatched", 0)),
        "dropped": {k: v for k, v in inputs.items() if k.startswith("dropped.")},
        "wall_s": time.monotonic() - t0,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.robot_wiring", description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=97)
    ap.add_argument("--env", default="city")
    ap.add_argument("--frames", type=int, default=375)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--json", required=True)
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args(argv)
    own_ros_domain()
    out = {"seed": args.seed, "env": args.env, "frames": args.frames, "variants": {}}
    with work_folder("airloop_wiring", args.seed, args.keep) as work:
        gt, _ = render_bag(work / "bag", args.seed, [args.env], args.frames)
        for v in args.variants:
            print(f"[wiring] {v}", flush=True)
            (work / v).mkdir()
            row = run_variant(work / v, work / "bag", gt, v, args.frames)
            out["variants"][v] = row
            print(f"[wiring] {v}: {json.dumps(jsonable(row))}", flush=True)
            write_json(args.json, jsonable(out), indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
