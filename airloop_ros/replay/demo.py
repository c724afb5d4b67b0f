"""``make demo``: a drifting synthetic run replayed through two airloop nodes, each feeding its own backend.

    .venv/bin/python -m airloop_ros.replay.demo [--envs meadow_summer,meadow_winter,city]
        [--frames-per-env 240] [--play-rate 1.0] [--odom-noise 1.0] [--out DIR] [--keep] [--together]

1. Renders the procedural world of ``bags_tools.synth`` into a bag (images,
   depth, camera info, drifting odometry with its covariance, ground truth,
   environment switches).
2. Starts two nodes (``python -m airloop_ros.loop_node.main``) with the synthetic preset
   (``airloop_ros/config/synthetic.yaml``) and only what the demo must set:
   ``/airloop_learning`` (lifelong training on) and ``/airloop_frozen``
   (``training.enabled`` false), and one pose-graph backend per node
   (``python -m airloop_ros.backend.pose_graph_node`` as ``/<node>_graph``, reading
   that node's ``keyframes`` and ``loop_candidates``).
3. Replays the bag with ``bags_tools.play`` (/clock included, 10 Hz stamps)
   once per node and its backend (``--together``: both in one replay, which
   overloads 2 cores), prints the candidates as they arrive, saves each node's state (to learn
   its keyframes) and asks each backend to write its graph and trajectories.
4. Prints, per environment and node: candidate precision / recall / R@100P
   (top-1 matches against ground truth from the poses), verified precision and
   relative pose error of verified candidates (median / p95, metres and
   degrees, against the ground-truth body ``T_match_query``), and the ATE
   (RMSE after a rigid alignment, :mod:`airloop_core.metrics.ate`) of the raw
   keyframe odometry and of the optimised keyframe path; writes a PNG plot
   (ground truth, odometry, optimised) and prints its path.

Everything happens in a ROS domain of its own (random unless ``--domain-id``);
every process started is stopped at the end (SIGINT, then kill). The replay
machinery is :mod:`airloop_ros.replay.bag_replay` and the scoring :mod:`airloop_ros.replay.scoring`, shared
with the benches. ``bags_tools`` is used here only: the node itself does not depend on it.
"""

from __future__ import annotations

import argparse
import io
import os
import random
import shutil
import sys
import tempfile
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

from airloop_ros.replay.bag_replay import NODES, PRESET, ReplayResult, backend_name, render_bag, run_replay
from airloop_ros.replay.scoring import (
    GT_DIST_M,
    GT_YAW_DEG,
    evaluate,
    evaluate_verified,
    node_trajectories,
    odometry_mismatch,
)
from airloop_ros.ros.messages import stamp_to_ns
from airloop_ros.settings import NodeConfig, read_params_file


def write_plot(path, trajectories: dict[str, dict[str, dict]]) -> Path:
    """PNG of ground truth, odometry and optimised x-y paths: one row per node, one column per
    environment (``trajectories[node][env]`` as returned by :func:`trajectory_ate`); atomic."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from airloop_core.atomic import atomic_write_bytes

    nodes = list(trajectories)
    envs = list(dict.fromkeys(e for n in nodes for e in trajectories[n]))
    if not nodes or not envs:
        raise ValueError("nothing to plot: no node has a trajectory")
    fig, axes = plt.subplots(len(nodes), len(envs), figsize=(4.2 * len(envs), 4.0 * len(nodes)), squeeze=False)
    for i, node in enumerate(nodes):
        for j, env in enumerate(envs):
            ax = axes[i][j]
            row = trajectories[node].get(env)
            ax.set_title(f"{node}: {env}", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            if row is None:
                ax.text(0.5, 0.5, "no keyframes", ha="center", transform=ax.transAxes)
                continue
            ax.plot(row["gt"][:, 0], row["gt"][:, 1], "k-", lw=1.5, label="ground truth")
            if row.get("odom") is not None:
                ax.plot(row["odom"][:, 0], row["odom"][:, 1], "r--", lw=1,
                        label=f"odometry (ATE {row['ate_odom']:.2f} m)")
            if row.get("opt") is not None:
                ax.plot(row["opt"][:, 0], row["opt"][:, 1], "b-", lw=1,
                        label=f"optimised (ATE {row['ate_opt']:.2f} m)")
            ax.legend(fontsize=7, loc="best")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def add_world_arguments(ap: argparse.ArgumentParser) -> None:
    """The demo world's and scoring's options (shared with bench/bench_demo.py)."""
    ap.add_argument("--envs", default="meadow_summer,meadow_winter,city")
    ap.add_argument("--frames-per-env", type=int, default=240)
    ap.add_argument("--play-rate", type=float, default=1.0, help="replay speed factor (the bag is 10 Hz)")
    ap.add_argument("--odom-noise", type=float, default=1.0, help="odometry drift scale (0: perfect odometry)")
    ap.add_argument("--threshold", type=float, default=-1.0,
                    help="similarity a published candidate needs to count (default: every published one)")
    ap.add_argument("--gt-dist", type=float, default=GT_DIST_M)
    ap.add_argument("--gt-yaw", type=float, default=GT_YAW_DEG)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Replay a drifting synthetic bag through two nodes and their "
                                             "pose-graph backends, with and without learning.")
    add_world_arguments(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="folder for the plot (default: a new temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (bag, states, logs, graphs)")
    ap.add_argument("--together", action="store_true",
                    help="replay both nodes at once (default: one replay per node, so neither is short of CPU)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID for the demo (default: a random one in 1..200, away from real robots)")
    ap.add_argument("--next-day", default="meadow_winter",
                    help="the second session: this condition of the first environment's place, a day later, from "
                         "the first day's states and graphs ('' for none)")
    # the first day: the meadow the next day revisits, and the city (another place)
    ap.set_defaults(envs="meadow_summer,city")
    args = ap.parse_args(argv)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id if args.domain_id is not None
                                      else random.SystemRandom().randint(1, 200))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    work = Path(tempfile.mkdtemp(prefix="airloop_demo_"))
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="airloop_demo_out_"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    try:
        return _run(args, work, out, t0)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"[demo] work folder kept: {work}")


def _run(args, work: Path, out: Path, t0: float) -> int:
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    bag = work / "synth_bag"
    print(f"[demo] rendering {len(envs)} environments x {args.frames_per_env} frames "
          f"(odometry drift x{args.odom_noise}) ...", flush=True)
    gt, odom = render_bag(bag, args.seed, envs, args.frames_per_env, args.odom_noise)

    seen = dict(gt)  # what show() can look stamps up in: the next day's bag joins it

    def show(name, msg):
        if msg.similarity < args.threshold:
            return
        e, pq = seen.get(stamp_to_ns(msg.query_stamp), ("?", None))
        em, pm = seen.get(stamp_to_ns(msg.match_stamp), ("?", None))
        d = float(np.linalg.norm(pq[:3] - pm[:3])) if pq is not None and pm is not None else float("nan")
        other = f" to {em}" if em != e else ""
        print(f"[{name}] {e}: keyframe {msg.query_keyframe_id} -> {msg.match_keyframe_id}{other} "
              f"sim {msg.similarity:.3f}{' verified' if msg.verified else ''} ({msg.source or 'appearance'}) "
              f"model v{msg.model_version} (poses {d:.1f} m apart)", flush=True)
    # One replay per node by default: two nodes and two backends together overload 2 cores (each drops
    # images), and a demo should show what one robot's node does. --together: both at once (faster).
    groups = [NODES] if args.together else [(n,) for n in NODES]
    res = ReplayResult()
    day1_dirs = {}
    for group in groups:
        sub = work / "_".join(group)
        sub.mkdir()
        day1_dirs.update({n: sub for n in group})
        one = run_replay(sub, bag, {n: n == NODES[0] for n in group}, play_rate=args.play_rate, n_images=len(gt),
                         on_candidate=show, log=lambda s: print(s, flush=True))
        for f in fields(ReplayResult):
            getattr(res, f.name).update(getattr(one, f.name))
    r = NodeConfig.from_params(read_params_file(PRESET)).retrieval
    excl_s, excl_n = float(r.exclude_recent_s), int(r.exclude_recent_keyframes)
    summaries, trajs = {}, {}
    for name in NODES:
        kfs = [(ns, env, gt[ns][1]) for ns, env in res.keyframes[name] if ns in gt]
        summaries[name] = (evaluate(kfs, res.matches[name], args.threshold, args.gt_dist, args.gt_yaw,
                                    excl_s, excl_n),
                           evaluate_verified(res.matches[name], gt, args.gt_dist, args.gt_yaw))
        trajs[name] = node_trajectories(res, name, gt, odom)
    print(format_summary(summaries, trajs, res, envs, args, excl_s, excl_n, len(gt), odom))
    if any(trajs[n] for n in NODES):
        plot = write_plot(out / "trajectories.png", trajs)
        print(f"[demo] trajectory plot: {plot}")
    if args.next_day:
        _next_day(args, work, out, gt, day1_dirs, envs, show, seen)
    print(f"[demo] done in {time.monotonic() - t0:.0f} s")
    return 0


def _next_day(args, work: Path, out: Path, gt1: dict, day1_dirs: dict, envs: list[str], show, seen: dict) -> None:
    """The second session (:mod:`airloop_ros.replay.demo_next_day`): run, print, plot."""
    from airloop_ros.replay import demo_next_day as nd
    from bags_tools.synth.world import DEFAULT_START_STAMP, ENVIRONMENTS
    place = ENVIRONMENTS[args.next_day].place
    same = [e for e in envs if ENVIRONMENTS[e].place == place]
    if not same:
        raise SystemExit(f"--next-day {args.next_day} is the {place}, which the first day ({','.join(envs)}) never "
                         "visited: nothing to find again")
    res, gt2 = nd.run_next_day(args, work, day1_dirs, DEFAULT_START_STAMP + nd.DAY_S, show, seen)
    scores = {n: nd.score_next_day(n, res, gt1, gt2, same[0], args.gt_dist, args.gt_yaw) for n in NODES}
    print(nd.format_next_day(scores, args.next_day))
    plot = nd.write_map_plot(out / "next_day_map.png", res, gt1, gt2, same[0], args.gt_dist, args.gt_yaw)
    print(f"[demo] next-day map (both days in one frame, the verified loops between them): {plot}")


def format_summary(summaries, trajs, res: ReplayResult, envs, args, excl_s, excl_n, n_images, odom=None) -> str:
    """The demo's closing table (text)."""
    def f(x, w=6):
        return f"{'-':>{w}}" if x != x else f"{x:{w}.2f}"
    lines = ["", f"Summary (top-1 candidates with similarity >= {args.threshold}; ground truth: within "
                 f"{args.gt_dist} m and {args.gt_yaw} deg, exclusion {excl_s} s / {excl_n} keyframes; "
                 "ATE: RMSE after rigid alignment, per environment)",
             f"{'environment':<15}{'node':<17}{'kf':>4}{'revis':>6}{'cand':>5}{'prec':>6}{'rec':>6}{'R@100P':>7}"
             f"{'verif':>6}{'v.prec':>7}{'m med':>6}{'m p95':>6}{'deg med':>8}{'deg p95':>8}"
             f"{'ATE odom':>9}{'ATE opt':>8}"]
    for env in envs:
        for name in summaries:
            c = summaries[name][0].get(env)
            if c is None:
                continue
            v = summaries[name][1].get(env, {})
            t = trajs[name].get(env, {})
            nan = float("nan")
            lines.append(f"{env:<15}{name:<17}{c['keyframes']:>4}{c['revisits']:>6}{c['predicted']:>5}"
                         f"{f(c['precision'])}{f(c['recall'])}{f(c['r_at_100p'], 7)}{v.get('verified', 0):>6}"
                         f"{f(v.get('precision', nan), 7)}{f(v.get('t_median', nan))}{f(v.get('t_p95', nan))}"
                         f"{f(v.get('r_median', nan), 8)}{f(v.get('r_p95', nan), 8)}"
                         f"{f(t.get('ate_odom', nan), 9)}{f(t.get('ate_opt', nan), 8)}")
    for name in summaries:
        inputs = res.inputs.get(name) or {}
        drops = {k[len('dropped.'):]: v for k, v in inputs.items() if k.startswith("dropped.")}
        b = res.backend_status.get(backend_name(name)) or {}
        lines.append(f"{name}: final model version {res.model_version.get(name)}; images received "
                     f"{inputs.get('images', '?')} of {n_images}; dropped inputs {drops or 'none'}; backend "
                     f"{b.get('graph_keyframes', '?')} keyframes, {b.get('loops_added', '?')} loops added "
                     f"of {b.get('candidates', '?')} candidates ({b.get('loop_unverified', 0)} unverified)")
        b = res.backend.get(backend_name(name))
        if b is not None and odom is not None:
            bad = odometry_mismatch(b[0], b[2], odom)
            if bad.any():
                lines.append(f"{name}: WARNING {int(bad.sum())} keyframe(s) published with a pose more than 1 cm "
                             f"from the bag's /odom at their stamp (first at {b[0][np.argmax(bad)]:.3f} s: "
                             f"{np.round(b[2][np.argmax(bad), :3], 2).tolist()}); included in the ATE above")
        if b is None:
            lines.append(f"{name}: its backend received no keyframes (the node publishes none on "
                         f"/{name}/keyframes): ATE opt is '-', ATE odom is of the node's keyframes")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
