"""End to end over DDS: does loop closure make the map better? Node + pose-graph backend on drifting synthetic worlds.

For each world seed (seeds the tests do not use): ``airloop-bags synth``'s world with its default
drifting odometry is written to a bag and replayed by ``bags_tools.play`` at ``--play-rate`` (1.0 =
the bag's 10 Hz) through two nodes with the synthetic preset (``airloop_ros.replay.bag_replay.node_cmd``):
``airloop_learning`` (training on) and ``airloop_frozen`` (training off), each feeding its own
backend (``airloop_pose_graph``, default parameters), plus a third backend fed by a relay that
forwards the learning node's candidates and injects wrong ones (``--wrong``, the share of the
candidates the backend gets: a verified candidate naming a keyframe really >= 10 m away by ground
truth, with a small claimed offset and the covariance of the real candidate it follows).

Reported per seed and node (all from the same replay):

- ATE (RMSE after a rigid SE(3) alignment, ``airloop_core.metrics.ate``, per environment) of the
  raw keyframe odometry and of the optimised keyframe path against ``/ground_truth/pose``; the
  acceptance (issue 10) is ATE opt <= 0.5 ATE odom with ATE odom >= 1 m;
- candidate precision / recall / R@100P of the published candidates, verified precision and pose
  error (``airloop_ros.replay.scoring.evaluate`` / ``evaluate_verified``);
- the same ATE without the keyframes the node published with a pose more than 1 cm from the
  bag's /odom at their stamp (columns marked *; ``kf wrong odom`` counts them: a node defect,
  not drift, that would otherwise dominate an environment's ATE); the acceptance is judged on *;
- ATE with the wrong candidates injected vs the clean learning backend;
- label precision (issue 10 part 3): of the pairs the learning node's training memory labels
  positive (its saved relations at the end of the run: the last environment's frames), more than
  the retrieval exclusion apart (revisits; neighbours are trivially right), the share truly
  within ``labels.pos_dist_m`` / ``labels.pos_yaw_deg`` by ground truth; run once with
  ``--pose-source odometry`` (raw drifting odometry, the default) and once with
  ``--pose-source backend`` (``labels.pose_source:=backend``, each node reading its backend's
  path). Next to it a proxy from the backend's files: the same rule applied to every
  same-environment keyframe pair with the raw keyframe odometry vs the optimised poses.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_slam [--seeds 31 32 33] [--envs meadow_summer,city]
        [--frames-per-env 500] [--odom-noise 1.0] [--play-rate 1.0] [--wrong 0.1] [--pose-source odometry|backend]
        [--json out.json] [--node-param K:=V ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from airloop_core.groundtruth import pose_differences, within
from airloop_ros.replay.bag_replay import NODES, PRESET, backend_name, render_bag, run_replay
from airloop_ros.replay.scoring import (
    GT_DIST_M,
    GT_YAW_DEG,
    evaluate,
    evaluate_verified,
    node_trajectories,
    odometry_mismatch,
)
from airloop_ros.ros.messages import stamp_to_ns
from airloop_ros.settings import read_params_file
from bench.results import write_json
from bench.seed_runs import node_params, own_ros_domain, work_folder

INJECTED = "airloop_learning_injected_graph"
RELAY_TOPIC = "/bench_relay/airloop_learning/loop_candidates"


def memory_label_precision(state_path, gt: dict, pos_dist: float, pos_yaw: float, min_dt_s: float) -> dict | None:
    """Of the pairs the node's saved training memory labels POSITIVE (its relations, from the poses
    it labelled with, plus verified loops), more than ``min_dt_s`` apart, the share within
    ``pos_dist`` m / ``pos_yaw`` deg by ground truth (looked up by stamp); None without a memory.
    The memory holds the frames of the environment the run ended in."""
    from airloop_core.checkpoint import load_checkpoint
    from airloop_core.memory.relations import POSITIVE

    state = load_checkpoint(state_path)
    mem = (state.get("learner") or {}).get("memory")
    if not mem or int(mem["size"]) == 0:
        return None
    keys = np.array(sorted(gt), dtype=np.int64)
    ns = np.rint(np.asarray(mem["stamp"], dtype=np.float64) * 1e9).astype(np.int64)
    hi = np.clip(np.searchsorted(keys, ns), 1, len(keys) - 1)
    near = np.where(np.abs(keys[hi] - ns) < np.abs(keys[hi - 1] - ns), keys[hi], keys[hi - 1])
    if np.any(np.abs(near - ns) > 1_000_000):
        raise ValueError("memory frames whose stamps are not frames of the bag")
    g = np.array([gt[int(n)][1] for n in near])
    rel = np.asarray(mem["relations"])
    iu = np.triu_indices(len(ns), 1)
    keep = np.abs(ns[iu[0]] - ns[iu[1]]) * 1e-9 > min_dt_s
    a, b = iu[0][keep], iu[1][keep]
    lab = rel[a, b] == POSITIVE
    tru = within(*pose_differences(g[a], g[b]), pos_dist, pos_yaw)
    nan = float("nan")
    return {"frames": int(len(ns)), "env": str(np.asarray(mem["env"])[-1]), "labelled": int(lab.sum()),
            "true": int(tru.sum()), "precision": float((lab & tru).sum() / lab.sum()) if lab.sum() else nan,
            "recall": float((lab & tru).sum() / tru.sum()) if tru.sum() else nan}


def label_precision(stamps_ns, envs, poses, gt_poses, pos_dist: float, pos_yaw: float, min_dt_s: float) -> dict:
    """Of the same-environment keyframe pairs more than ``min_dt_s`` apart that ``poses`` put within
    ``pos_dist`` m and ``pos_yaw`` deg (the label rule's positives), the share the ground truth
    puts within it too; ``recall``: the share of the ground truth's such pairs that ``poses`` find."""
    t = np.asarray(stamps_ns, dtype=np.int64)
    e = np.asarray(envs)
    p, g = np.asarray(poses, dtype=np.float64), np.asarray(gt_poses, dtype=np.float64)
    iu = np.triu_indices(len(t), 1)
    keep = (e[iu[0]] == e[iu[1]]) & (np.abs(t[iu[0]] - t[iu[1]]) * 1e-9 > min_dt_s)
    a, b = iu[0][keep], iu[1][keep]
    if not len(a):
        return {"labelled": 0, "true": 0, "precision": float("nan"), "recall": float("nan")}
    lab = within(*pose_differences(p[a], p[b]), pos_dist, pos_yaw)
    tru = within(*pose_differences(g[a], g[b]), pos_dist, pos_yaw)
    nan = float("nan")
    return {"labelled": int(lab.sum()), "true": int(tru.sum()),
            "precision": float((lab & tru).sum() / lab.sum()) if lab.sum() else nan,
            "recall": float((lab & tru).sum() / tru.sum()) if tru.sum() else nan}


class WrongCandidateRelay:
    """Forwards a node's candidates to :data:`RELAY_TOPIC` and, after a real verified one, injects a
    wrong one with probability ``share / (1 - share)`` (so ``share`` of what the backend gets)."""

    def __init__(self, node: str, gt: dict, share: float, seed: int):
        self.node, self.gt, self.share = node, gt, share
        self.rng = np.random.default_rng([seed, 77])
        self.keyframes: list[tuple[int, int]] = []  # (id, stamp_ns) of the node's keyframes
        self.forwarded = self.injected = self.no_wrong_match = 0
        self.lock = threading.Lock()

    def __call__(self, probe) -> None:
        from airloop_msgs.msg import Keyframe, LoopCandidate

        from airloop_ros.ros.qos import CANDIDATE_QOS, KEYFRAME_QOS

        self.LoopCandidate = LoopCandidate
        self.pub = probe.create_publisher(LoopCandidate, RELAY_TOPIC, CANDIDATE_QOS)
        probe.create_subscription(Keyframe, f"/{self.node}/keyframes", self._on_keyframe, KEYFRAME_QOS)
        probe.create_subscription(LoopCandidate, f"/{self.node}/loop_candidates", self._on_candidate, CANDIDATE_QOS)

    def _on_keyframe(self, msg) -> None:
        with self.lock:
            self.keyframes.append((int(msg.keyframe_id), stamp_to_ns(msg.header.stamp)))

    def _on_candidate(self, msg) -> None:
        self.pub.publish(msg)
        self.forwarded += 1
        if not msg.verified or self.rng.random() >= self.share / (1.0 - self.share):
            return
        q_ns = stamp_to_ns(msg.query_stamp)
        q = self.gt.get(q_ns)
        with self.lock:
            older = [(k, ns) for k, ns in self.keyframes if ns < q_ns - 20 * 10**9]
        far = [(k, ns) for k, ns in older if q is not None and ns in self.gt and self.gt[ns][0] == q[0]
               and np.linalg.norm(self.gt[ns][1][:3] - q[1][:3]) >= 10.0]
        if not far:
            self.no_wrong_match += 1
            return
        k, ns = far[int(self.rng.integers(len(far)))]
        w = self.LoopCandidate()
        w.header = msg.header
        w.query_keyframe_id, w.query_stamp = msg.query_keyframe_id, msg.query_stamp
        w.match_keyframe_id = k
        w.match_stamp.sec, w.match_stamp.nanosec = ns // 10**9, ns % 10**9
        w.similarity, w.model_version, w.verified = msg.similarity, msg.model_version, True
        w.environment = msg.environment
        yaw = np.deg2rad(self.rng.uniform(-20, 20))
        p = w.relative_pose_match_query
        p.position.x, p.position.y = float(self.rng.uniform(-2, 2)), float(self.rng.uniform(-2, 2))
        p.orientation.z, p.orientation.w = float(np.sin(yaw / 2)), float(np.cos(yaw / 2))
        w.covariance = list(msg.covariance)
        self.pub.publish(w)
        self.injected += 1


def run_seed(seed: int, args, work: Path, extra: dict) -> dict:
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    bag = work / "bag"
    t0 = time.monotonic()
    gt, odom = render_bag(bag, seed, envs, args.frames_per_env, odom_noise=args.odom_noise)
    relay = WrongCandidateRelay(NODES[0], gt, args.wrong, seed)

    def node_extra(name):
        if args.pose_source == "odometry":
            return extra
        return {**extra, "labels.pose_source": "backend", "labels.backend_path_topic": f"/{backend_name(name)}/path"}
    nodes = [n for n in NODES if n.split("_", 1)[1] in args.nodes]
    injected = NODES[0] in nodes  # the relay forwards the learning node's candidates
    res = run_replay(work, bag, {n: n == NODES[0] for n in nodes}, play_rate=args.play_rate, n_images=len(gt),
                     node_extra=node_extra, extra_backends={INJECTED: (NODES[0], RELAY_TOPIC)} if injected else None,
                     relay=relay if injected else None,
                     include_memory=True, log=lambda s: print(f"[seed {seed}] {s}", flush=True))
    p = read_params_file(PRESET)
    p.update(extra)  # strings; the values used below are converted
    excl_s, excl_n = float(p["retrieval.exclude_recent_s"]), int(p["retrieval.exclude_recent_keyframes"])
    pos_d, pos_y = float(p["labels.pos_dist_m"]), float(p["labels.pos_yaw_deg"])
    out = {"seed": seed, "envs": envs, "frames": len(gt), "odom_noise": args.odom_noise, "wall_s": None, "nodes": {},
           "pose_source": args.pose_source,
           "relay": {"forwarded": relay.forwarded, "injected": relay.injected,
                     "no_wrong_match": relay.no_wrong_match}}
    for name in nodes:
        kfs = [(ns, env, gt[ns][1]) for ns, env in res.keyframes[name] if ns in gt]
        cand = evaluate(kfs, res.matches[name], -1.0, args.gt_dist, args.gt_yaw, excl_s, excl_n)
        ver = evaluate_verified(res.matches[name], gt, args.gt_dist, args.gt_yaw)
        row = {"keyframes": len(kfs), "model_version": res.model_version[name],
               "images": (res.inputs[name] or {}).get("images"),
               "dropped": {k: v for k, v in (res.inputs[name] or {}).items() if k.startswith("dropped.")},
               "backend": {k: res.backend_status.get(backend_name(name), {}).get(k)
                           for k in ("graph_keyframes", "candidates", "loops_added", "loop_unverified")},
               "candidates": cand, "verified": ver}
        backends = [("clean", backend_name(name))] + ([("injected", INJECTED)] if name == NODES[0] and injected else [])
        for label, bname in backends:
            traj = node_trajectories(res, name, gt, odom, backend=bname)
            good = node_trajectories(res, name, gt, odom, backend=bname, skip_mismatch=True)
            row[f"ate_{label}"] = {env: {"n": t["n"], "odom": t["ate_odom"], "opt": t["ate_opt"],
                                         "odom_valid": good.get(env, {}).get("ate_odom"),
                                         "opt_valid": good.get(env, {}).get("ate_opt")}
                                   for env, t in traj.items()}
            if label == "injected":
                row["backend_injected"] = {k: res.backend_status.get(bname, {}).get(k)
                                           for k in ("graph_keyframes", "candidates", "loops_added")}
        b = res.backend.get(backend_name(name))
        if b is not None:
            st, opt, odo = b
            bad = odometry_mismatch(st, odo, odom)
            row["keyframes_wrong_odometry"] = int(bad.sum())
            ns = [int(round(s * 1e9)) for s in st]
            # The TUM file rounds stamps; map each back to the nearest ground-truth stamp.
            keys = np.array(sorted(gt))
            ns = [int(keys[np.argmin(np.abs(keys - n))]) for n in ns]
            e = [gt[n][0] for n in ns]
            g = np.array([gt[n][1] for n in ns])
            row["labels"] = {"odometry": label_precision(ns, e, odo, g, pos_d, pos_y, excl_s),
                             "optimised": label_precision(ns, e, opt, g, pos_d, pos_y, excl_s)}
        row["memory_labels"] = memory_label_precision(work / f"{name}.ckpt", gt, pos_d, pos_y, excl_s)
        out["nodes"][name] = row
    out["wall_s"] = round(time.monotonic() - t0, 1)
    return out


def _f(x, w=7):
    return f"{'-':>{w}}" if x is None or x != x else f"{x:{w}.2f}"


def table(results: list[dict]) -> str:
    lines = ["| seed | env | node | kf | cand | prec | rec | R@100P | verified | v.prec | m p95 | deg p95 "
             "| ATE odom (m) | ATE opt (m) | opt/odom | ATE odom* | ATE opt* | opt*/odom* | pass* | ATE opt +wrong "
             "| ATE opt* +wrong | kf wrong odom | pose-label prec odom / opt |",
             "|" + "---|" * 24]
    for r in results:
        for name, row in r["nodes"].items():
            for env in r["envs"]:
                c = row["candidates"].get(env, {})
                v = row["verified"].get(env, {})
                a = row["ate_clean"].get(env, {})
                inj = row.get("ate_injected", {}).get(env, {})
                ratio = a.get("opt", float("nan")) / a["odom"] if a.get("odom") else float("nan")
                vo, vp = a.get("odom_valid"), a.get("opt_valid")
                vratio = vp / vo if vo and vp is not None else float("nan")
                lab = row.get("labels", {})
                ok = "yes" if (vo or 0) >= 1.0 and vratio <= 0.5 else ("no" if (vo or 0) >= 1.0 else "odom < 1 m")
                lines.append(
                    f"| {r['seed']} | {env} | {name} | {c.get('keyframes', 0)} | {c.get('predicted', 0)} "
                    f"| {_f(c.get('precision'), 4)} | {_f(c.get('recall'), 4)} | {_f(c.get('r_at_100p'), 4)} "
                    f"| {v.get('verified', 0)} | {_f(v.get('precision'), 4)} | {_f(v.get('t_p95'), 4)} "
                    f"| {_f(v.get('r_p95'), 4)} | {_f(a.get('odom'), 5)} | {_f(a.get('opt'), 5)} | {_f(ratio, 4)} "
                    f"| {_f(vo, 5)} | {_f(vp, 5)} | {_f(vratio, 4)} | {ok} | {_f(inj.get('opt'), 5)} "
                    f"| {_f(inj.get('opt_valid'), 5)} | {row.get('keyframes_wrong_odometry', '-')} "
                    f"| {_f(lab.get('odometry', {}).get('precision'), 4)} / "
                    f"{_f(lab.get('optimised', {}).get('precision'), 4)} |")
    lines += ["", "| seed | node | labels.pose_source | memory env | memory frames | revisit pairs labelled positive "
              "| truly within (precision) | true pairs found (recall) |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for name, row in r["nodes"].items():
            m = row.get("memory_labels")
            if m:
                lines.append(f"| {r['seed']} | {name} | {r['pose_source']} | {m['env']} | {m['frames']} "
                             f"| {m['labelled']} | {_f(m['precision'], 4)} | {_f(m['recall'], 4)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_slam", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[31, 32, 33])
    ap.add_argument("--envs", default="meadow_summer,city")
    ap.add_argument("--frames-per-env", type=int, default=500)
    ap.add_argument("--odom-noise", type=float, default=1.0,
                    help="scale of the synthetic odometry drift model (airloop-bags synth --odom-noise)")
    ap.add_argument("--play-rate", type=float, default=1.0)
    ap.add_argument("--wrong", type=float, default=0.1, help="share of injected wrong candidates (0 <= x < 1)")
    ap.add_argument("--gt-dist", type=float, default=GT_DIST_M)
    ap.add_argument("--gt-yaw", type=float, default=GT_YAW_DEG)
    ap.add_argument("--node-param", action="append", default=[], metavar="KEY:=VALUE",
                    help="extra -p for both nodes (e.g. labels.pose_source:=backend)")
    ap.add_argument("--pose-source", choices=("odometry", "backend"), default="odometry",
                    help="labels.pose_source of the nodes (backend: each reads its own backend's path)")
    ap.add_argument("--nodes", nargs="+", choices=("learning", "frozen"), default=["learning", "frozen"],
                    help="which nodes share the replay (one alone leaves it the whole machine)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args(argv)
    if not 0 <= args.wrong < 1:
        ap.error(f"--wrong must be in [0, 1), got {args.wrong}")
    extra = node_params(ap, args.node_param)
    own_ros_domain()
    results = []
    print(f"load average at start: {os.getloadavg()}", flush=True)
    for seed in args.seeds:
        with work_folder("bench_slam", seed, args.keep) as work:
            results.append(run_seed(seed, args, work, extra))
        r = results[-1]
        print(f"[seed {seed}] done in {r['wall_s']} s; relay {r['relay']}; load average {os.getloadavg()}",
              flush=True)
        for name, row in r["nodes"].items():
            print(f"[seed {seed}] {name}: backend {row['backend']}; images {row['images']}; dropped "
                  f"{row['dropped'] or 'none'}; memory labels {row['memory_labels']}; pose-label proxy "
                  f"{row.get('labels')}", flush=True)
    print()
    print(table(results))
    if args.json:
        write_json(args.json, results, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
