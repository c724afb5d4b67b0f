"""``make demo``: a synthetic bag replayed through two airloop nodes, with and without learning.

    .venv/bin/python -m airloop_ros.demo [--envs meadow_summer,meadow_winter,city]
        [--frames-per-env 240] [--play-rate 1.0] [--backbone efficientnet_lite0]
        [--threshold 0.9] [--workdir DIR] [--keep]

1. Renders the procedural world of ``bags_tools.synth`` into a bag (images,
   odometry, ground truth, environment switches).
2. Starts two node processes (``python -m airloop_ros.main``) on the same
   topics with ``use_sim_time``: ``/airloop_learning`` (lifelong training on)
   and ``/airloop_frozen`` (training off, the pretrained backbone as is). Both
   publish every keyframe's best match (``retrieval.min_similarity = -1``), so
   the thresholds can be compared offline on the same replay.
3. Replays the bag with ``bags_tools.play`` (/clock included), prints the
   accepted candidates (similarity >= ``--threshold``) as they arrive, then
   saves each node's state to learn which keyframes it made.
4. Prints, per environment and node, precision and recall at the threshold and
   the recall at 100 % precision (best threshold in hindsight), against ground
   truth from the poses: a match is right when the two keyframes are within
   ``--gt-dist`` metres and ``--gt-yaw`` degrees; a keyframe is a revisit when
   some earlier keyframe of its environment outside the exclusion window is.

Everything happens in a ROS domain of its own (random unless ``--domain-id``);
every process started is stopped at the end (SIGINT, then kill).
``bags_tools`` (bag writing, the synthetic world, the player) is used here only:
the node itself does not depend on it.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from airloop_core.groundtruth import same_place
from airloop_core.metrics import candidate_metrics

NODES = ("airloop_learning", "airloop_frozen")
EXCLUDE_S = 10.0
EXCLUDE_N = 10


@dataclass(frozen=True)
class Match:
    query_stamp_ns: int
    match_stamp_ns: int
    similarity: float


def evaluate(keyframes: list[tuple[int, str, np.ndarray]], matches: list[Match], threshold: float,
             gt_dist: float, gt_yaw_deg: float, exclude_s: float, exclude_n: int) -> dict[str, dict]:
    """Per-environment precision/recall of top-1 matches.

    ``keyframes``: (stamp_ns, env, pose7) of every keyframe the node made, in
    order. A pair is a true loop when both keyframes are in one environment
    and :func:`airloop_core.groundtruth.same_place` within ``gt_dist`` metres
    and ``gt_yaw_deg`` degrees. A keyframe is a *revisit* when an earlier
    keyframe of its environment, older than ``exclude_s`` and not among its
    ``exclude_n`` predecessors, forms a true loop with it. Precision, recall
    (over revisits) and ``r_at_100p`` are
    :func:`airloop_core.metrics.candidate_metrics` of the matches.
    """
    by_stamp = {ns: (i, env, pose) for i, (ns, env, pose) in enumerate(keyframes)}
    per_env_kfs: dict[str, list[int]] = {}
    for i, (_, env, _) in enumerate(keyframes):
        per_env_kfs.setdefault(env, []).append(i)

    def true_loop(a, b):
        (_, ea, pa), (_, eb, pb) = keyframes[a], keyframes[b]
        return ea == eb and bool(same_place(pa, pb, gt_dist, gt_yaw_deg))

    revisits: dict[str, int] = {}
    for env, idx in per_env_kfs.items():
        n = 0
        for pos, i in enumerate(idx):
            t = keyframes[i][0]
            older = idx[:max(0, pos - exclude_n)]
            if any((t - keyframes[j][0]) * 1e-9 > exclude_s and true_loop(i, j) for j in older):
                n += 1
        revisits[env] = n
    scored: dict[str, list[tuple[float, bool]]] = {env: [] for env in per_env_kfs}
    for m in matches:
        q, r = by_stamp.get(m.query_stamp_ns), by_stamp.get(m.match_stamp_ns)
        if q is None or r is None:
            continue  # not a keyframe of this node's saved database (should not happen)
        scored[q[1]].append((m.similarity, true_loop(q[0], r[0])))
    out = {}
    for env in per_env_kfs:
        sims = [sim for sim, _ in scored[env]]
        oks = np.array([ok for _, ok in scored[env]], dtype=bool)
        out[env] = {"keyframes": len(per_env_kfs[env]), "revisits": revisits[env],
                    **candidate_metrics(sims, oks, revisits[env], threshold)}
    return out


# ------------------------------------------------------------------------------------ driver
def _node_cmd(name: str, args, state: Path, learning: bool) -> list[str]:
    p = {
        "use_sim_time": "true", "model.backbone": args.backbone, "model.freeze_stages": str(args.freeze_stages),
        "training.store": "features" if args.freeze_stages > 0 else "frames",
        "training.enabled": "true" if learning else "false", "training.max_steps_per_s": str(args.max_steps_per_s),
        "training.min_frames": "24", "retrieval.min_similarity": "-1.0",
        "retrieval.exclude_recent_s": str(EXCLUDE_S), "retrieval.exclude_recent_keyframes": str(EXCLUDE_N),
        "keyframes.min_distance_m": "1.0", "keyframes.min_rotation_deg": "20.0", "keyframes.max_interval_s": "0.0",
        "labels.pos_dist_m": "2.0", "labels.pos_yaw_deg": "30.0", "labels.neg_dist_m": "8.0",
        "labels.neg_yaw_deg": "60.0", "state_path": str(state), "load_on_start": "false",
        "autosave_period_s": "0.0", "torch_threads": "1", "image.queue_size": "64", "odom.wait_s": "1.0",
        "training.snapshot_every_steps": "5", "reembed.min_version_delta": str(args.reembed_delta),
        "diagnostics.period_s": "0.5",
    }
    cmd = [sys.executable, "-m", "airloop_ros.main", "--ros-args", "-r", f"__node:={name}"]
    for k, v in p.items():
        cmd += ["-p", f"{k}:={v}"]
    return cmd


def _stop(proc: subprocess.Popen, timeout: float = 20.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Replay a synthetic bag through the node, with and without learning.")
    ap.add_argument("--envs", default="meadow_summer,meadow_winter,city")
    ap.add_argument("--frames-per-env", type=int, default=240)
    ap.add_argument("--rate", type=float, default=10.0, help="frame rate of the bag stamps (Hz)")
    ap.add_argument("--play-rate", type=float, default=0.5, help="replay speed factor")
    ap.add_argument("--backbone", default="efficientnet_lite0")
    ap.add_argument("--freeze-stages", type=int, default=5)
    ap.add_argument("--max-steps-per-s", type=float, default=0.0, help="0: train as fast as the CPU allows")
    ap.add_argument("--reembed-delta", type=int, default=20, help="reembed.min_version_delta of the nodes")
    ap.add_argument("--threshold", type=float, default=0.9)
    ap.add_argument("--gt-dist", type=float, default=3.0)
    ap.add_argument("--gt-yaw", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--keep", action="store_true", help="keep the work folder (bag, states, logs)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID for the demo (default: a random one in 1..200, away from real robots)")
    args = ap.parse_args(argv)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id if args.domain_id is not None
                                      else random.SystemRandom().randint(1, 200))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    work = Path(args.workdir or tempfile.mkdtemp(prefix="airloop_demo_"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    procs: list[subprocess.Popen] = []
    logs = []
    try:
        return _run(args, work, procs, logs, t0)
    finally:
        for p in procs:
            _stop(p)
        for fh in logs:
            fh.close()
        if not args.keep and args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


def _run(args, work: Path, procs, logs, t0) -> int:
    from bags_tools import frames as bag_frames
    from bags_tools.synth import world

    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    bag = work / "synth_bag"
    gt: dict[int, tuple[str, np.ndarray]] = {}

    def recorded(records):
        for r in records:
            gt[int(round(r.stamp * 1e9))] = (r.env, np.asarray(r.pose, dtype=np.float64))
            yield r
    print(f"[demo] rendering {len(envs)} environments x {args.frames_per_env} frames ...", flush=True)
    bag_frames.write_bag(recorded(world.generate(args.seed, envs, args.frames_per_env, rate_hz=args.rate)), bag,
                    overwrite=True, quiet=True, total=len(envs) * args.frames_per_env)
    n_images = len(gt)

    from airloop_msgs.msg import LoopCandidate

    from airloop_ros.database import KeyframeDatabase
    from airloop_ros.engine import sidecar_path
    from airloop_ros.node import CANDIDATE_QOS
    from airloop_ros.testing import RosHarness, wait_for

    states = {n: work / f"{n}.ckpt" for n in NODES}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for name in NODES:
        fh = open(work / f"{name}.log", "w")
        logs.append(fh)
        procs.append(subprocess.Popen(_node_cmd(name, args, states[name], name == NODES[0]), env=env,
                                      stdout=fh, stderr=subprocess.STDOUT))
    h = RosHarness()
    try:
        probe = h.probe("airloop_demo")
        got: dict[str, list[Match]] = {n: [] for n in NODES}
        lock = threading.Lock()

        def listener(name):
            def cb(msg: LoopCandidate):
                m = Match(msg.query_stamp.sec * 10**9 + msg.query_stamp.nanosec,
                          msg.match_stamp.sec * 10**9 + msg.match_stamp.nanosec, float(msg.similarity))
                with lock:
                    got[name].append(m)
                if m.similarity >= args.threshold:
                    e, pq = gt.get(m.query_stamp_ns, ("?", None))
                    _, pm = gt.get(m.match_stamp_ns, ("?", None))
                    d = float(np.linalg.norm(pq[:3] - pm[:3])) if pq is not None and pm is not None else float("nan")
                    print(f"[{name}] {e}: keyframe {msg.query_keyframe_id} -> {msg.match_keyframe_id} "
                          f"sim {m.similarity:.3f} model v{msg.model_version} (poses {d:.1f} m apart)", flush=True)
            return cb
        for name in NODES:
            probe.create_subscription(LoopCandidate, f"/{name}/loop_candidates", listener(name), CANDIDATE_QOS)

        def ready():
            for p in procs:
                if p.poll() is not None:
                    raise RuntimeError(f"a node exited early (code {p.returncode}); see {work}/*.log")
            return all(any(st.hardware_id == f"/{n}" for arr in probe.got(probe.diagnostics) for st in arr.status)
                       for n in NODES)
        wait_for(ready, 120, "both nodes up")
        print(f"[demo] nodes up after {time.monotonic() - t0:.0f} s; replaying {n_images} frames "
              f"at {args.play_rate}x ...", flush=True)
        play = subprocess.Popen([sys.executable, "-m", "bags_tools.play", str(bag), "--rate", str(args.play_rate),
                                 "--topics", "/camera/image_raw", "/odom", "/airloop/environment",
                                 "--wait-for-subscribers", "2", "--wait-timeout", "60"],
                                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(play)
        _, err = play.communicate(timeout=max(600.0, 3 * n_images / args.rate / args.play_rate))
        if play.returncode != 0:
            raise RuntimeError(f"bag player failed: {err.strip()}")

        def status(name, part):
            for arr in reversed(probe.got(probe.diagnostics)):
                for st in arr.status:
                    if st.hardware_id == f"/{name}" and st.name.endswith(part):
                        return {kv.key: kv.value for kv in st.values}
            return None

        # Done when, for both nodes, nothing is queued and the keyframe count stopped moving for
        # four diagnostics periods (images the DDS layer dropped never arrive; counted as missing).
        history: dict = {n: [] for n in NODES}

        def settled():
            for n in NODES:
                s, r = status(n, "inputs"), status(n, "retrieval")
                if not s or not r:
                    return False
                if not history[n] or history[n][-1] != (s["images"], r["keyframes"], s["image_queue"]):
                    history[n].append((s["images"], r["keyframes"], s["image_queue"]))
                    history[n + "_t"] = time.monotonic()
            return all(history[n][-1][2] == "0" and time.monotonic() - history[n + "_t"] > 2.0 for n in NODES)
        wait_for(settled, 300, "both nodes finished the replay")
        summaries = {}
        for name in NODES:
            r = _call_save(probe, name)
            db, _ = KeyframeDatabase.load(sidecar_path(str(states[name])))
            kfs = [(db.record(i).stamp_ns, db.record(i).env, gt[db.record(i).stamp_ns][1])
                   for i in db.ids()]
            with lock:
                matches = list(got[name])
            summaries[name] = (evaluate(kfs, matches, args.threshold, args.gt_dist, args.gt_yaw, EXCLUDE_S,
                                        EXCLUDE_N), int(r.model_version), status(name, "inputs"))
        _print_summary(summaries, envs, args, time.monotonic() - t0, n_images)
        return 0
    finally:
        h.close()


def _call_save(probe, name):
    from airloop_msgs.srv import SaveState
    old = probe.target
    probe.target = f"/{name}"
    try:
        r = probe.call(SaveState, "save_state", timeout=120, path="", include_memory=False)
    finally:
        probe.target = old
    if not r.success:
        raise RuntimeError(f"{name}: save_state failed: {r.message}")
    return r


def _print_summary(summaries, envs, args, elapsed, n_images) -> None:
    def f(x):
        return "  -  " if x != x else f"{x:5.2f}"
    print()
    print(f"Summary (top-1 match per keyframe; threshold {args.threshold}; ground truth: within "
          f"{args.gt_dist} m and {args.gt_yaw} deg, exclusion {EXCLUDE_S} s / {EXCLUDE_N} keyframes)")
    print(f"{'environment':<16}{'node':<18}{'keyframes':>10}{'revisits':>9}{'accepted':>9}"
          f"{'precision':>10}{'recall':>8}{'R@100P':>8}")
    for env in envs:
        for name in NODES:
            res = summaries[name][0].get(env)
            if res is None:
                continue
            print(f"{env:<16}{name:<18}{res['keyframes']:>10}{res['revisits']:>9}{res['predicted']:>9}"
                  f"{f(res['precision']):>10}{f(res['recall']):>8}{f(res['r_at_100p']):>8}")
    for name in NODES:
        _, version, inputs = summaries[name]
        drops = {k[len('dropped.'):]: v for k, v in (inputs or {}).items() if k.startswith("dropped.")}
        got = (inputs or {}).get("images", "?")
        print(f"{name}: final model version {version}; images received {got} of {n_images}; "
              f"dropped inputs {drops or 'none'}")
    print(f"[demo] done in {elapsed:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
