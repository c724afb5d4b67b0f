"""Where on today's route the revisits of older sessions lie, from the synthetic world's ground truth
alone (no rendering, no node): a floor on any descriptor's wait for its first cross-session loop.

    .venv/bin/python -m bench.route_revisits --seeds S [S ...] [--sessions ENV ...] [--frames N]
        [--json OUT]

For each seed and each session after the first: the first frame of today's route that is a revisit
(:func:`airloop_core.groundtruth.same_place`, the thresholds ``bench.sessions`` scores with) of any
frame an older session drove, the first frame of ``--run`` revisit frames in a row (a stretch long
enough to verify, not a crossing) with the keyframes the shipped keyframe rule keeps before it (on
ground truth, so an estimate of the node's count on odometry), and the share of today's frames that are revisits. A session whose
first revisit comes late cannot be tied in sooner by a better descriptor: nothing before it is the
same place seen the same way."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from airloop_core.atomic import atomic_write_text
from airloop_core.groundtruth import same_place
from bags_tools.synth.world import resolve_environments, route_poses
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.settings.spec import defaults
from bench.sessions import DEFAULT_FRAMES, DEFAULT_SESSIONS, GT_DIST_M, GT_YAW_DEG


def first_revisits(today: np.ndarray, older: np.ndarray, gt_dist: float, gt_yaw: float) -> np.ndarray:
    """Boolean per row of ``today`` (n, 7): within ``gt_dist`` m and ``gt_yaw`` deg of a row of ``older``."""
    if len(older) == 0:
        return np.zeros(len(today), dtype=bool)
    hit = np.zeros(len(today), dtype=bool)
    for start in range(0, len(today), 256):  # bounded memory: 256 x len(older) at a time
        block = today[start:start + 256]
        hit[start:start + 256] = same_place(block[:, None, :], older[None, :, :], gt_dist, gt_yaw).any(1)
    return hit


def first_run(hit: np.ndarray, length: int) -> int | None:
    """The first index that starts ``length`` consecutive True in ``hit``; None: no such run."""
    if length < 1:
        raise ValueError(f"run length must be at least 1, got {length}")
    count = 0
    for i, h in enumerate(hit):
        count = count + 1 if h else 0
        if count == length:
            return i - length + 1
    return None


def keyframe_index(poses: np.ndarray, frame: int | None, rate_hz: float = 10.0) -> int | None:
    """How many keyframes the shipped keyframe rule (on ground truth, no timer) keeps before ``frame``."""
    if frame is None:
        return None
    p = defaults()
    rule = KeyframeSelector(p["keyframes.min_distance_m"], p["keyframes.min_rotation_deg"], max_interval_s=0.0)
    return sum(rule.consider(i / rate_hz, poses[i]) is not None for i in range(frame))


def session_rows(seed: int, sessions, frames: int, gt_dist: float, gt_yaw: float, run: int) -> list[dict]:
    """One row per session after the first: its first revisit frame, the first frame of ``run`` revisit
    frames in a row (None: none), and the share of today's frames that are revisits."""
    poses = [route_poses(seed, name, frames)[2] for name in sessions]
    rows = []
    for i in range(1, len(sessions)):
        hit = first_revisits(poses[i], np.concatenate(poses[:i]), gt_dist, gt_yaw)
        first = int(np.argmax(hit)) if hit.any() else None
        rows.append({"seed": seed, "session": sessions[i], "first_revisit_frame": first,
                     "first_sustained_frame": first_run(hit, run), "revisit_share": float(hit.mean())})
        rows[-1]["keyframes_before_sustained"] = keyframe_index(poses[i], rows[-1]["first_sustained_frame"])
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.route_revisits", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--sessions", nargs="+", default=list(DEFAULT_SESSIONS))
    ap.add_argument("--frames", type=int, default=DEFAULT_FRAMES)
    ap.add_argument("--gt-dist", type=float, default=GT_DIST_M)
    ap.add_argument("--gt-yaw", type=float, default=GT_YAW_DEG)
    ap.add_argument("--run", type=int, default=20,
                    help="frames in a row that make a sustained revisit (default 20: 2 s at 10 Hz)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if len(args.sessions) < 2:
        ap.error("--sessions: at least two, the first is the map the others revisit")
    if args.run < 1:
        ap.error(f"--run: at least 1, got {args.run}")
    if args.frames < 2:
        ap.error(f"--frames: at least 2, got {args.frames}")
    try:
        sessions = resolve_environments(args.sessions)
    except (KeyError, ValueError) as exc:
        ap.error(f"--sessions: {exc.args[0]}")
    bad = [s for s in args.seeds if s < 0]
    if bad:
        ap.error(f"--seeds: non-negative integers, got {bad}")
    rows = [r for seed in args.seeds for r in session_rows(seed, sessions, args.frames, args.gt_dist, args.gt_yaw,
                                                                   args.run)]
    print(f"{'seed':>5} {'session':<18} {'first revisit frame':>20} {'first of ' + str(args.run) + ' in a row':>18}"
          f" {'kf before it':>12} {'revisit share':>14}")
    for r in rows:
        first, run, kf = ("none" if r[k] is None else r[k]
                          for k in ("first_revisit_frame", "first_sustained_frame", "keyframes_before_sustained"))
        print(f"{r['seed']:>5} {r['session']:<18} {first:>20} {run:>18} {kf:>12} {r['revisit_share']:>14.2f}")
    if args.json:
        config = {k: v for k, v in vars(args).items() if k != "json"}
        atomic_write_text(args.json, json.dumps({"config": config, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
