"""A fleet over DDS on this machine: bytes per shared keyframe and end-to-end latency, 2 and 4 robots.

N ``airloop_node`` processes under ``/robot1`` ... ``/robotN`` (``fleet.enabled``, one frozen tiny
model, verification on) drive the same synthetic meadow in convoy: robot k takes the world's frames
k, k + N, k + 2N, ..., so at every step each robot is within one frame of another robot's earlier
keyframe. This process publishes every robot's odometry, depth, CameraInfo and image at ``--rate``
frames per second per robot (wall clock, not paced on the nodes: an overloaded node drops, and the
drops are counted), and records:

* bytes per shared keyframe: the CDR size of each ``airloop_msgs/SharedKeyframe`` received, with
  its verification payload and without it (the same message with the feature fields emptied);
* share latency: image published -> that keyframe's SharedKeyframe received here;
* end-to-end latency: image published -> the inter-robot LoopCandidate of that query received here;
* per robot: images taken, drops by reason (the node's ``inputs`` diagnostics), keyframes shared,
  inter-robot verifications / candidates, and the node process's CPU seconds (``/proc``).

The probe runs in this process, so its own callbacks' delays are part of the latencies.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_fleet [--robots 2,4] [--steps 40] [--rate 2]
        [--seed 5] [--json docs/results/fleet/results.json]
"""

from __future__ import annotations

import argparse
import array
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
import rclpy.node
from airloop_msgs.msg import LoopCandidate
from airloop_msgs.msg import SharedKeyframe as SharedMsg
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo, Image

from airloop_ros.ros.messages import fill_pose, stamp_to_ns
from airloop_ros.ros.qos import CANDIDATE_QOS, FLEET_QOS
from airloop_ros.testing.sensors import ns, render_route
from bags_tools.synth.mounting import MOUNT
from bags_tools.synth.world import SynthEnvironment
from bench.process_stat import cpu_seconds, stat_fields
from bench.results import write_json

ROOT = Path(__file__).resolve().parents[1]
TOPIC = "/airloop/fleet/keyframes"
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
NODE_ARGS = ["-p", "model.backbone:=tiny", "-p", "model.dim:=64", "-p", "model.input_height:=120",
             "-p", "model.input_width:=160", "-p", "training.enabled:=false",
             "-p", "keyframes.min_distance_m:=0.0", "-p", "keyframes.min_rotation_deg:=0.0",
             "-p", "keyframes.max_interval_s:=0.05", "-p", "retrieval.min_similarity:=-1.0",
             "-p", "retrieval.exclude_recent_s:=1000000.0", "-p", "verification.top_k:=1",
             "-p", "fleet.enabled:=true", "-p", "fleet.top_k:=3", "-p", "autosave_period_s:=0.0",
             "-p", "diagnostics.period_s:=0.5", "-p", "torch_threads:=1",
             # the world's camera mount (the odometry is base_link's; no tf here)
             "-p", "verification.body_T_camera:=[" + ",".join(f"{v!r}" for v in MOUNT.body_T_camera_pose7) + "]"]


def messages(rec):
    """(CameraInfo, Odometry, depth Image, colour Image) of one world frame, built before the run."""
    stamp = rclpy.time.Time(nanoseconds=ns(rec)).to_msg()
    info = CameraInfo(width=rec.image.shape[1], height=rec.image.shape[0])
    info.k = [float(v) for v in rec.K.reshape(9)]
    o = Odometry()
    o.header.stamp, o.header.frame_id = stamp, "odom"
    fill_pose(o.pose.pose, rec.pose)
    z = rec.depth.astype(np.float32)
    d = Image(height=z.shape[0], width=z.shape[1], encoding="32FC1", step=z.shape[1] * 4, data=z.tobytes())
    d.header.stamp = stamp
    img = Image(height=rec.image.shape[0], width=rec.image.shape[1], encoding="rgb8", step=rec.image.shape[1] * 3,
                data=np.ascontiguousarray(rec.image).tobytes())
    img.header.stamp, img.header.frame_id = stamp, "camera"
    return info, o, d, img


def cpu_s(pid: int) -> float:
    """CPU seconds of ``pid`` so far; NaN when it is gone."""
    try:
        return cpu_seconds(stat_fields(pid))
    except (OSError, IndexError, ValueError):
        return float("nan")


def pct(values, q):
    return round(float(np.percentile(values, q)), 4) if len(values) else None


class Probe:
    def __init__(self, context, robots):
        self.node = n = rclpy.node.Node("fleet_bench", context=context)
        self.lock = threading.Lock()
        self.pubs = {r: [n.create_publisher(CameraInfo, f"/{r}/camera/camera_info", RELIABLE),
                         n.create_publisher(Odometry, f"/{r}/odom", RELIABLE),
                         n.create_publisher(Image, f"/{r}/camera/depth/image_raw", RELIABLE),
                         n.create_publisher(Image, f"/{r}/camera/image_raw", RELIABLE)] for r in robots}
        self.published: dict[tuple[str, int], float] = {}
        self.shared: list[tuple[float, SharedMsg]] = []
        self.candidates: list[tuple[float, str, LoopCandidate]] = []
        self.diag: dict[str, dict] = {}
        for r in robots:
            n.create_subscription(LoopCandidate, f"/{r}/airloop_node/loop_candidates",
                                  lambda m, r=r: self._keep(self.candidates, (time.monotonic(), r, m)), CANDIDATE_QOS)
        n.create_subscription(SharedMsg, TOPIC, lambda m: self._keep(self.shared, (time.monotonic(), m)), FLEET_QOS)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)

    def _keep(self, store, item):
        with self.lock:
            store.append(item)

    def _on_diag(self, arr):
        with self.lock:
            for st in arr.status:
                self.diag[st.name] = {kv.key: kv.value for kv in st.values}

    def publish(self, robot, msgs, stamp_ns):
        for pub, m in zip(self.pubs[robot], msgs):
            pub.publish(m)
        with self.lock:
            self.published[(robot, stamp_ns)] = time.monotonic()


def run(n_robots: int, routes: dict, rate: float, log_dir: Path) -> dict:
    robots = [f"robot{k + 1}" for k in range(n_robots)]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    procs = {}
    for r in robots:
        with open(log_dir / f"{n_robots}_{r}.log", "w") as log:
            procs[r] = subprocess.Popen([sys.executable, "-m", "airloop_ros.loop_node.main", "--ros-args", "-r", f"__ns:=/{r}",
                                         *NODE_ARGS], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                        start_new_session=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    probe = Probe(ctx, robots)
    ex.add_node(probe.node)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    load0 = os.getloadavg()[0]
    try:
        n = probe.node
        deadline = time.monotonic() + 240
        while not (n.count_publishers(TOPIC) == n_robots and n.count_subscribers(TOPIC) == n_robots + 1
                   and all(probe.pubs[r][3].get_subscription_count() == 1 for r in robots)):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"nodes not up (see {log_dir})")
            time.sleep(0.1)
        time.sleep(2.0)  # the nodes' own readers and writers on the fleet topic match each other too
        cpu0 = {r: cpu_s(p.pid) for r, p in procs.items()}
        steps = len(routes[robots[0]])
        t0 = time.monotonic()
        for s in range(steps):
            for r in robots:
                rec, msgs = routes[r][s]
                probe.publish(r, msgs, ns(rec))
            time.sleep(max(0.0, t0 + (s + 1) / rate - time.monotonic()))
        drive_s = time.monotonic() - t0
        want = {(r, ns(routes[r][s][0])) for r in robots for s in range(steps)}
        end = time.monotonic() + 30
        while time.monotonic() < end:  # let the queues drain: every keyframe shared (or given up after 30 s)
            with probe.lock:
                got = {(m.robot_id, stamp_to_ns(m.header.stamp)) for _, m in probe.shared}
            if want <= got:
                break
            time.sleep(0.2)
        time.sleep(1.5)  # last candidates and one more diagnostics period
        cpu = {r: round(cpu_s(p.pid) - cpu0[r], 1) for r, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
        ex.shutdown(timeout_sec=5)
        probe.node.destroy_node()
        rclpy.try_shutdown(context=ctx)

    with probe.lock:
        shared, candidates, published, diag = list(probe.shared), list(probe.candidates), dict(probe.published), \
            dict(probe.diag)
    full, bare, share_lat, with_features = [], [], [], 0
    for t, m in shared:
        full.append(len(serialize_message(m)))
        stripped = SharedMsg()
        for k in SharedMsg.get_fields_and_field_types():
            setattr(stripped, k, getattr(m, k))
        stripped.feature_kind = ""
        stripped.keypoints, stripped.white = array.array("f"), array.array("f")
        stripped.local_descriptors = stripped.depth_fp16 = stripped.colours = b""
        bare.append(len(serialize_message(stripped)))
        with_features += bool(m.feature_kind)
        key = (m.robot_id, stamp_to_ns(m.header.stamp))
        if key in published:
            share_lat.append(t - published[key])
    e2e = []
    inter = [c for c in candidates if c[2].match_robot]
    for t, r, c in inter:
        key = (r, stamp_to_ns(c.query_stamp))
        if key in published:
            e2e.append(t - published[key])
    per_robot = {}
    for r in robots:
        inputs = diag.get(f"/{r}/airloop_node: inputs", {})
        fleet = diag.get(f"/{r}/airloop_node: fleet", {})
        ver = diag.get(f"/{r}/airloop_node: verification", {})
        per_robot[r] = {
            "images_sent": len(routes[r]), "images": int(inputs.get("images", 0)),
            "dropped": {k[len("dropped."):]: int(v) for k, v in inputs.items() if k.startswith("dropped.")},
            "shared": int(fleet.get("shared", 0)), "received": int(fleet.get("received", 0)),
            "stored": int(fleet.get("stored", 0)), "refused": int(fleet.get("refused", 0)),
            "verifications_inter_robot": int(fleet.get("verifications_inter_robot", 0)),
            "verified_inter_robot": int(fleet.get("verifications_inter_robot_accepted", 0)),
            "inter_robot_candidates_received": sum(1 for _, rr, _c in inter if rr == r),
            "verification_time_median_ms": float(ver.get("time_median_ms", "nan")),
            "cpu_s": cpu[r]}
    return {"robots": n_robots, "steps": steps, "rate_hz_per_robot": rate, "drive_s": round(drive_s, 1),
            "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2),
            "shared_received": len(shared), "shared_with_features": with_features,
            "bytes_per_keyframe": {"median": pct(full, 50), "max": max(full) if full else None},
            "bytes_per_keyframe_descriptor_only": {"median": pct(bare, 50)},
            "share_latency_s": {"p50": pct(share_lat, 50), "p95": pct(share_lat, 95), "n": len(share_lat)},
            "end_to_end_latency_s": {"p50": pct(e2e, 50), "p95": pct(e2e, 95),
                                     "max": round(max(e2e), 4) if e2e else None, "n": len(e2e)},
            "dropped_total": sum(sum(v["dropped"].values()) for v in per_robot.values()),
            "per_robot": per_robot}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_fleet", description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="2,4")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--rate", type=float, default=2.0, help="frames per second per robot (wall clock)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    sizes = [int(x) for x in a.robots.split(",")]
    frames = max(sizes) * a.steps
    t = time.monotonic()
    # the first frames of the meadow's route sampled at 1000 frames (about 0.35 m apart), 10 Hz stamps
    env = SynthEnvironment(a.seed, "meadow_summer", 1000)
    recs = render_route(env, frames)
    print(f"rendered {frames} frames in {time.monotonic() - t:.1f} s", flush=True)
    out = {"command": " ".join(["python -m bench.bench_fleet", *(argv if argv is not None else sys.argv[1:])]),
           "seed": a.seed, "cpus": os.cpu_count(), "runs": []}
    log_dir = Path(tempfile.mkdtemp(prefix="bench_fleet_"))
    for n in sizes:
        routes = {f"robot{k + 1}": [(recs[i], messages(recs[i])) for i in range(k, n * a.steps, n)]
                  for k in range(n)}
        res = run(n, routes, a.rate, log_dir)
        out["runs"].append(res)
        print(json.dumps({k: v for k, v in res.items() if k != "per_robot"}), flush=True)
        for r, v in res["per_robot"].items():
            print(f"  {r}: {json.dumps(v)}", flush=True)
    print(f"node logs: {log_dir}")
    print("\n| robots | rate/robot | bytes/keyframe (with verification payload) | descriptor only | "
          "share latency p50 / p95 | publish -> inter-robot candidate p50 / p95 (n) | drops | node CPU s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for res in out["runs"]:
        s, e = res["share_latency_s"], res["end_to_end_latency_s"]
        cpu = ", ".join(f"{v['cpu_s']}" for v in res["per_robot"].values())
        print(f"| {res['robots']} | {res['rate_hz_per_robot']:g} Hz | {res['bytes_per_keyframe']['median']} | "
              f"{res['bytes_per_keyframe_descriptor_only']['median']} | {s['p50']} / {s['p95']} s | "
              f"{e['p50']} / {e['p95']} s ({e['n']}) | {res['dropped_total']} | {cpu} |")
    if a.json:
        write_json(a.json, out, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
