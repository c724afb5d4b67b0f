"""``make demo``'s second session: the next day, the same place under another condition.

Each node of the first session (learning, frozen) is started again as a fresh process from the
state it saved, with a fresh backend from the graph its backend wrote (as a robot's next day
would: ``load_on_start``, ``graph.load_dir``), and drives the next-day bag: the meadow under
another condition (default winter), stamped a day later, with an odometry of its own. Matches
to the other environments are searched (``retrieval.within_environment:=false``: the only
override; the synthetic preset keeps it true because its first-day worlds are different places).
The session is printed as it goes (every loop to yesterday, with its source: appearance or
proximity), then scored (:mod:`airloop_core.metrics.sessions`): the tie-in into yesterday's map,
the verified loops to yesterday (correct and wrong), their recall of today's revisits, the
anchored ATE (today's optimised keyframes in yesterday's frame under one alignment fitted on
yesterday's meadow keyframes, against today's raw odometry under the same alignment). The plot
shows both days in that one frame and draws each verified loop between its two keyframes.
"""

from __future__ import annotations

import shutil
from dataclasses import fields
from pathlib import Path

import numpy as np

from airloop_core.metrics.sessions import anchored_alignment, anchored_ate, revisit_stamps, verified_loops
from airloop_ros.replay.demo import NODES, ReplayResult, backend_name, render_bag, run_replay

__all__ = ["DAY_S", "run_next_day", "score_next_day", "format_next_day", "loop_segments", "write_map_plot"]

DAY_S = 86400.0
NEXT_DAY = {"retrieval.within_environment": "false"}


def run_next_day(args, work: Path, day1_dirs: dict[str, Path], start_stamp: float, show,
                 seen: dict) -> tuple[ReplayResult, dict]:
    """Render the next-day bag and replay it through each node from its first-day state and graph.

    ``day1_dirs``: node -> the folder its first-day replay wrote (state, graph); ``seen``: the ground
    truth ``show`` looks stamps up in (the next day's joins it). Returns the merged
    :class:`ReplayResult` and the bag's ground truth {stamp_ns: (env, pose7)}."""
    bag = work / "next_day_bag"
    print(f"[demo] next day: rendering {args.next_day} x {args.frames_per_env} frames, a day later ...", flush=True)
    gt, _ = render_bag(bag, args.seed, [args.next_day], args.frames_per_env, args.odom_noise, start_stamp=start_stamp)
    seen.update(gt)
    res = ReplayResult()
    for name in NODES:
        sub = work / f"{name}_next_day"
        sub.mkdir()
        for f in day1_dirs[name].iterdir():  # the state file and its keyframe store, where the node looks
            if f.name.startswith(f"{name}.ckpt"):
                shutil.copy2(f, sub / f.name)
        one = run_replay(sub, bag, {name: name == NODES[0]}, play_rate=args.play_rate, n_images=len(gt),
                         node_extra={**NEXT_DAY, "load_on_start": "true"}, include_memory=True,
                         backend_extra={"graph.load_dir": str(day1_dirs[name] / backend_name(name))},
                         on_candidate=show, log=lambda s: print(s, flush=True))
        for f in fields(ReplayResult):
            getattr(res, f.name).update(getattr(one, f.name))
    return res, gt


def score_next_day(name: str, res: ReplayResult, gt1: dict, gt2: dict, place_env: str, gt_dist: float,
                   gt_yaw: float) -> dict:
    """One node's next day: tie-in, loops to yesterday (all / correct / by source), recall, anchored ATE.

    ``place_env``: yesterday's environment of the same place (the alignment is fitted on its keyframes)."""
    gt = {**gt1, **gt2}
    kf = [ns for ns, _ in res.keyframes.get(name, [])]
    yesterday = {ns for ns in kf if ns in gt1}
    today = {ns for ns in kf if ns in gt2}
    revisits = revisit_stamps({ns: gt2[ns][1] for ns in today}, {ns: gt1[ns][1] for ns in yesterday}, gt_dist, gt_yaw)
    loops = verified_loops(res.matches.get(name, []), gt, today, yesterday, revisits, gt_dist, gt_yaw)
    prox = res.proximity.get(name) or {}
    out = {"keyframes": len(today), "revisits": len(revisits), "loops": loops,
           "tied_in": str(prox.get("tied_in", "")).lower() == "true",
           "keyframes_until_tie_in": int(prox.get("keyframes_until_tie_in", -1) or -1),
           "images": (res.inputs.get(name) or {}).get("images"),
           "dropped": {k: v for k, v in (res.inputs.get(name) or {}).items() if k.startswith("dropped.")}}
    traj = res.backend.get(backend_name(name))
    first = {ns for ns in yesterday if gt1[ns][0] == place_env}
    out["anchored_ate_opt"], out["anchored_ate_odom"] = (anchored_ate(*traj, gt, first, today)
                                                         if traj is not None else (float("nan"),) * 2)
    return out


def format_next_day(scores: dict[str, dict], env: str) -> str:
    def f(x):
        return "-" if x is None or x != x else f"{x:.2f}"
    lines = ["", f"Next day ({env}, the same place, from yesterday's state and graph; loops to yesterday: "
                 "correct = the two keyframes within the ground-truth rule)",
             f"{'node':<17}{'kf':>4}{'revis':>6}{'tied in at kf':>14}{'loops':>6}{'correct':>8}{'by prox.':>9}"
             f"{'recall':>7}{'pose ok':>8}{'ATE odom':>9}{'ATE opt':>8}  dropped"]
    for name, s in scores.items():
        a = s["loops"]["all"]
        tied = str(s["keyframes_until_tie_in"]) if s["tied_in"] else "never"
        lines.append(f"{name:<17}{s['keyframes']:>4}{s['revisits']:>6}{tied:>14}{a['verified']:>6}{a['correct']:>8}"
                     f"{s['loops']['proximity']['verified']:>9}{f(a['recall']):>7}{f(a['pose_ok']):>8}"
                     f"{f(s['anchored_ate_odom']):>9}{f(s['anchored_ate_opt']):>8}  {s['dropped'] or 'none'}")
    lines.append("(ATE: today's keyframes in yesterday's frame under ONE alignment fitted on yesterday's; a session "
                 "never tied in lies anywhere.)")
    return "\n".join(lines)


def loop_segments(matches, where: dict, gt1: dict, gt2: dict, gt_dist: float, gt_yaw: float) -> list[tuple]:
    """(query position, match position, correct) of each verified loop from today (``gt2``) to yesterday
    (``gt1``) whose keyframes both have a position in ``where`` (stamp_ns -> (3,))."""
    from airloop_core.groundtruth import same_place

    out = []
    for m in matches:
        a, b = where.get(m.query_stamp_ns), where.get(m.match_stamp_ns)
        if not m.verified or a is None or b is None or m.query_stamp_ns not in gt2 or m.match_stamp_ns not in gt1:
            continue
        out.append((a, b, bool(same_place(gt2[m.query_stamp_ns][1], gt1[m.match_stamp_ns][1], gt_dist, gt_yaw))))
    return out


def _path(ax, xyz: np.ndarray, *style, gap_m: float = 5.0, **kw) -> None:
    """A path as a line, broken where consecutive keyframes are more than ``gap_m`` apart (a route's
    jump, another segment), so no straight line crosses the map."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if not len(xyz):
        return
    jump = np.flatnonzero(np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1) > gap_m) + 1
    xy = np.insert(xyz[:, :2], jump, np.nan, axis=0)
    ax.plot(xy[:, 0], xy[:, 1], *style, **kw)


def write_map_plot(path, res: ReplayResult, gt1: dict, gt2: dict, place_env: str, gt_dist: float,
                   gt_yaw: float) -> Path:
    """PNG, one panel per node: both days in yesterday's map frame (one alignment fitted on yesterday's
    keyframes of the place), today's raw odometry under it, and every verified loop to yesterday drawn
    between its keyframes' optimised positions (green: correct, red: wrong); atomic."""
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from airloop_core.atomic import atomic_write_bytes

    gt = {**gt1, **gt2}
    fig, axes = plt.subplots(1, len(NODES), figsize=(6.5 * len(NODES), 6), squeeze=False)
    for ax, name in zip(axes[0], NODES):
        traj = res.backend.get(backend_name(name))
        ax.set_title(name)
        ax.set_aspect("equal")
        for d, style, label in ((gt1, "0.75", "ground truth, yesterday"), (gt2, "k:", "ground truth, today")):
            pts = np.array([d[ns][1][:3] for ns in sorted(d) if d is gt2 or d[ns][0] == place_env]).reshape(-1, 3)
            _path(ax, pts, style, lw=1, label=label)
        if traj is None:
            continue
        st, opt, odo = traj
        first = {ns for ns, (e, _) in gt1.items() if e == place_env}
        near, close, R, t = anchored_alignment(st, opt, gt, first)
        if R is None:
            ax.text(0.5, 0.5, "yesterday's keyframes not in the graph", transform=ax.transAxes, ha="center")
            continue
        o = opt[:, :3] @ R.T + t
        w = odo[:, :3] @ R.T + t
        old = close & np.isin(near, list(first))  # yesterday's keyframes of this place (not the city)
        new = close & np.isin(near, list(gt2))
        _path(ax, o[old], "b-", lw=1, label="optimised, yesterday")
        _path(ax, w[new], "-", color="orange", lw=1, label="today's odometry")
        _path(ax, o[new], "g-", lw=1.5, label="optimised, today")
        segments = loop_segments(res.matches.get(name, []), {int(n): o[i] for i, n in enumerate(near) if close[i]},
                                 gt1, gt2, gt_dist, gt_yaw)
        n_ok = sum(ok for _, _, ok in segments)
        n_bad = len(segments) - n_ok
        for a, b, ok in segments:
            ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="tab:green" if ok else "red", lw=0.6, alpha=0.8)
        ax.plot([], [], "-", color="tab:green", label=f"verified loop, correct ({n_ok})")
        ax.plot([], [], "-", color="red", label=f"verified loop, wrong ({n_bad})")
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)
