"""Many sessions of one site: does the node find yesterday's (and the day before's) map, session after session?

    .venv/bin/python -m bench.sessions --seeds S [S ...] [--sessions ENV ...] [--frames N] --json OUT
        [--idle-steps N] [--params-file YAML] [--gt-dist M] [--gt-yaw DEG] [--keep]

Per world seed, one site (default: the meadow) is visited in ``--sessions`` (default meadow_summer,
meadow_winter, meadow_fog, meadow_night, meadow_dense_fog: one layout and one world frame under five
conditions), one bag each, the stamps of session k starting a day after those of session k-1 (a
real clock moves on). Every session is a FRESH ``airloop_node`` process started from the state the
previous session saved (``load_on_start``; state file and keyframe store copied, training memory
included) and a fresh ``airloop_pose_graph`` started from the previous session's graph
(``graph.load_dir``). Two chains of sessions, in separate replays: the learning node (the synthetic
preset the demo uses, plus only ``retrieval.within_environment:=false``, which a multi-session user
sets since the environments are conditions of one site) and the frozen node (the same, training off).
Both read their backend's map poses (:func:`airloop_ros.replay.bag_replay.node_cmd` points ``proximity.poses_topic`` at
``/<node>_graph/keyframe_poses``, the backend's name in these replays).

Reported per session after the first, per node kind (ground truth: two keyframes within ``--gt-dist``
m and ``--gt-yaw`` deg, :func:`airloop_core.groundtruth.same_place`; a *revisit* is one of today's
keyframes with such a keyframe in an older session):

- appearance-only cross-session retrieval: today's keyframes ranked against ALL older sessions'
  keyframes by the cosine of their descriptors, computed here offline from the keyframe store's
  thumbnails with the model the node STARTED the session with (the state saved at the end of the
  previous session): ``appearance_r1`` / ``appearance_rk`` over the revisits, K = the node's
  ``verification.top_k``;
- tie-in: the node's ``<node>: proximity`` diagnostics (``tied_in``, ``keyframes_until_tie_in``) when
  the node publishes them; otherwise the bench's own figure, the index in today's keyframe order of
  the first keyframe with a verified candidate to an older session (the first loop the backend can
  tie today's segment in with; it needs a consistent second one, so this is a lower bound).
  ``tie_in_from`` says which;
- verified cross-session loops (query today, match any older session): their recall of today's
  revisits, precision and the share with a pose error within 0.5 m and 5 deg, also split by
  ``LoopCandidate.source`` (appearance / proximity; "unlabelled" when a node leaves it empty);
- anchored ATE: today's optimised keyframes in the first session's frame under ONE rigid alignment
  fitted on the first session's keyframes (a session never tied in lies anywhere), next to today's
  raw odometry under the same alignment; within-session verified precision; images dropped (the
  node's ``dropped.*`` input counters, summed);
- at the end, forgetting: the first session's keyframes queried against the first session's
  keyframes outside the node's temporal exclusion (``retrieval.exclude_recent_s`` and
  ``retrieval.exclude_recent_keyframes``, :func:`airloop_ros.replay.scoring.retrieval_recall`), R@1 with the
  final model and with the model at the end of the first session.

Between sessions the robot is parked. With ``--idle-steps N`` a third chain, ``learning_idle``, is the
learning node given that time: after each session (but the last) ``airloop-train STATE --steps N``
consolidates its saved state (N steps on its memory, the database re-embedded) before the next
session's node starts from it; the summary then adds it beside the other two, and its paired
differences to the frozen node and to the learning node without the parked time.

The JSON (written atomically; NaN, nothing to score, as null): ``args``; ``summary`` with, per node
kind, a list over the sessions after the first (``session``: 1-based, so 2, 3, ...) of means over
seeds (``appearance_r1``, ``appearance_rk``, ``tied_in`` {``all``: tied on every seed, ``share``},
``keyframes_until_tie_in`` (over the seeds that tied), ``keyframes_until_tie_in_censored`` (a seed
that never tied counts today's keyframe count), ``keyframes_until_first_loop`` (the bench's tie-in
index: keyframes before the first verified loop to an older session, the part of the wait a descriptor
and the verifier set; none counts today's keyframe count), ``revisits_before_first_loop`` and
``revisits_before_tie_in`` (today's revisits passed before either: the wait without the keyframes that
have no older keyframe of the same place), ``verified_recall``, ``verified_precision``,
``anchored_ate_opt`` (and its median over seeds), ``anchored_ate_odom``, ``images_dropped``,
``images_missing`` (frames that never reached the node), ...), ``paired_r1_last`` and
``paired_until_tie_in_last`` (learning - frozen at the last session, censored form, ``mean``, ``low``,
``high``, ``n``: :func:`airloop_core.metrics.paired.paired_difference`), ``paired_first_loop_last``
(the same for ``keyframes_until_first_loop``), ``paired_revisits_before_tie_in_last`` and ``forgetting``; ``seeds``:
the per-seed raw rows (per node kind ``sessions`` and ``forgetting``) with their ``wall_s``;
``wall_s``: seed -> seconds.

The tie-in, the summary over seeds and its table are :mod:`bench.sessions_summary`'s.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from airloop_core.metrics.sessions import (
    anchored_ate,
    cross_session_recall,
    revisit_stamps,
    verified_loops,
    within_session_precision,
)
from airloop_ros.replay.scoring import GT_DIST_M, GT_YAW_DEG
from bench.results import jsonable, write_json
from bench.seed_runs import own_ros_domain, work_folder
from bench.sessions_summary import (
    IDLE,
    KINDS,
    NAN,
    format_table,
    images_dropped,
    revisits_after_tie_in,
    revisits_before,
    summarise,
    tie_in,
    tie_in_index,
)

DEFAULT_SESSIONS = ("meadow_summer", "meadow_winter", "meadow_fog", "meadow_night", "meadow_dense_fog")
# One seed (5 sessions x 2 node kinds, 10 Hz real time, ~90 s a replay) took 1042 s at 800 frames on the
# 2-core development machine with other work on it (load ~4): well within 40 min. 800 frames drive the
# ~400 m route at ~5 m/s, a keyframe every ~1.5 m (~270 a session).
DEFAULT_FRAMES = 800
CROSS = {"retrieval.within_environment": "false"}
DAY_S = 86400.0


# ------------------------------------------------------------------------------------ arguments
def parse_args(argv=None) -> argparse.Namespace:
    from bags_tools.synth.world import ENVIRONMENTS

    ap = argparse.ArgumentParser(prog="python -m bench.sessions", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", required=True, help="world seeds (one chain of sessions each)")
    ap.add_argument("--sessions", nargs="+", default=list(DEFAULT_SESSIONS),
                    help="the environment of each session, in order (conditions of one place)")
    ap.add_argument("--idle-steps", type=int, default=0,
                    help="training steps while parked between sessions (airloop-train): adds the learning_idle chain")
    ap.add_argument("--frames", type=int, default=DEFAULT_FRAMES,
                    help="frames per session (10 Hz). A session drives its whole route (about 400 m) in them: "
                         "below about 200 the robot moves faster than the backend's graph.max_speed_mps "
                         "(30 m/s) and every keyframe starts a segment of its own (odometry_jump)")
    ap.add_argument("--gt-dist", type=float, default=GT_DIST_M)
    ap.add_argument("--gt-yaw", type=float, default=GT_YAW_DEG)
    ap.add_argument("--json", required=True, help="where the results go (written atomically)")
    ap.add_argument("--keep", action="store_true", help="keep each seed's work folder (bags, states, logs)")
    ap.add_argument("--params-file", default=None,
                    help="the nodes' parameter file (default: the synthetic preset, what `make demo` runs); "
                         "also what the states are read and consolidated with")
    args = ap.parse_args(argv)
    from airloop_ros.replay.bag_replay import PRESET

    args.params_file = str(Path(args.params_file or PRESET).resolve())
    if not os.path.isfile(args.params_file):
        ap.error(f"--params-file {args.params_file}: no such file")
    unknown = [e for e in args.sessions if e not in ENVIRONMENTS]
    if unknown:
        ap.error(f"unknown environment {unknown[0]!r} in --sessions; available: {', '.join(ENVIRONMENTS)}")
    if len(args.sessions) < 2:
        ap.error(f"--sessions needs at least 2 sessions (a first one and one that finds it), got {args.sessions}")
    places = {ENVIRONMENTS[e].place for e in args.sessions}
    if len(places) > 1:  # ground-truth poses of two places do not compare
        ap.error(f"--sessions must be conditions of one place, got places {sorted(places)}")
    if args.idle_steps < 0:
        ap.error(f"--idle-steps must be >= 0, got {args.idle_steps}")
    if args.frames < 20:
        ap.error(f"--frames must be >= 20, got {args.frames}")
    if any(s < 0 for s in args.seeds):
        ap.error(f"seeds must be >= 0, got {args.seeds}")
    if len(set(args.seeds)) != len(args.seeds):
        ap.error(f"seeds listed twice: {args.seeds}")
    Path(args.json).resolve().parent.mkdir(parents=True, exist_ok=True)
    return args


# ------------------------------------------------------------------------------------ the runs
def node_params(params_file) -> dict:
    """The node's parameters as the replays set them (``params_file`` + CROSS), typed, to read its states."""
    from airloop_ros.settings import read_params_file

    p = read_params_file(params_file)
    p["retrieval.within_environment"] = False
    p["state.adopt_config"] = True  # only the model is wanted here, whatever the learner settings
    return p


def load_state(path: Path, p: dict):
    """(model snapshot in eval mode, its version, keyframe database) of a saved node state."""
    from airloop_ros.pipeline.training.state_file import read_state

    st = read_state(str(path), p)
    model, version = st.learner.snapshot_model()
    return model, int(version), st.db


def embed(model, thumbs: np.ndarray, batch: int = 32) -> np.ndarray:
    """Descriptors of thumbnails as the node computes them: through the frozen trunk's float16 output
    when the model has frozen stages (the node's trunk cache), else the whole network."""
    from airloop_core.model.embed import embed_frames, embed_trunk_features, trunk_features

    out = []
    for i in range(0, len(thumbs), batch):
        x = thumbs[i:i + batch]
        out.append(embed_trunk_features(model, trunk_features(model, x)) if getattr(model, "freeze_stages", 0)
                   else embed_frames(model, x))
    return np.concatenate(out) if out else np.zeros((0, 1), np.float32)


def db_keyframes(db, gt: dict) -> list[tuple[int, int]]:
    """(keyframe id, stamp_ns) of the database's keyframes with ground truth, by stamp."""
    rows = [(kid, db.record(kid).stamp_ns) for kid in db.ids()]
    return sorted(((k, ns) for k, ns in rows if ns in gt), key=lambda r: r[1])


def run_chain(kind: str, args, bags: list, work: Path, log) -> tuple[list, list[Path]]:
    """Replay every session for one node kind, each from the previous one's state and graph."""
    from airloop_ros.replay.bag_replay import backend_name, run_replay

    name = f"airloop_{kind}"
    bname = backend_name(name)
    results, dirs = [], []
    for k, (bag, (gt, _)) in enumerate(bags):
        w = work / f"{name}_s{k + 1}"
        w.mkdir()
        extra, backend_extra = dict(CROSS), None
        if k:
            prev = dirs[-1]
            for f in prev.iterdir():  # the state file and its keyframe store, where today's node looks
                if f.name.startswith(f"{name}.ckpt"):
                    shutil.copy2(f, w / f.name)
            extra["load_on_start"] = "true"
            backend_extra = {"graph.load_dir": str(prev / bname)}
        t0 = time.monotonic()
        res = run_replay(w, bag, {name: kind != "frozen"}, n_images=len(gt), node_extra=extra,
                         params_file=args.params_file,
                         backend_extra=backend_extra, include_memory=True,
                         log=lambda s: log(f"[{name} s{k + 1}] {s}"))
        if kind == IDLE and k + 1 < len(bags):
            consolidate_parked(w / f"{name}.ckpt", args.idle_steps, args.params_file,
                               log=lambda s: log(f"[{name} s{k + 1}] {s}"))
        log(f"[{name} s{k + 1}] {args.sessions[k]}: {len(res.keyframes[name])} keyframes in the database, "
            f"{len(res.matches[name])} candidates, {time.monotonic() - t0:.0f} s")
        results.append(res)
        dirs.append(w)
    return results, dirs


def consolidate_parked(state: Path, steps: int, params_file, log) -> dict:
    """The robot parked between sessions: ``airloop-train STATE --steps N`` (its own process, as on a robot)."""
    import subprocess

    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "airloop_ros.pipeline.training.train_cli", str(state), "--steps", str(steps),
                          "--params-file", str(params_file)], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"airloop-train failed on {state}: {out.stderr.strip()[-2000:]}")
    report = json.loads(out.stdout.strip().splitlines()[-1])
    log(f"parked: {report['steps']} steps on {report['memory']} memory items, database re-embedded "
        f"({time.monotonic() - t0:.0f} s)")
    return report


def score_chain(kind: str, args, bags: list, results: list, dirs: list[Path]) -> dict:
    """The per-session figures (sessions after the first) and the forgetting probe of one node kind."""
    from airloop_ros.replay.bag_replay import backend_name
    from airloop_ros.replay.scoring import retrieval_recall
    from airloop_ros.settings import read_params_file

    name = f"airloop_{kind}"
    bname = backend_name(name)
    pre = read_params_file(args.params_file)
    top_k = int(pre["verification.top_k"])
    p = node_params(args.params_file)
    gt = {ns: v for _, (g, _) in bags for ns, v in g.items()}
    session_stamps = [set(g) for _, (g, _) in bags]
    sessions, prev_model, prev_version, first = [], None, None, None
    for k, res in enumerate(results):
        model, version, db = load_state(dirs[k] / f"{name}.ckpt", p)
        try:
            kfs = db_keyframes(db, gt)
            today_ids = [kid for kid, ns in kfs if ns in session_stamps[k]]
            today = {ns for _, ns in kfs if ns in session_stamps[k]}
            older_kf = [(kid, ns) for kid, ns in kfs if any(ns in session_stamps[j] for j in range(k))]
            if k == 0:  # kept for the forgetting probe at the end
                first = {"stamps": [ns for _, ns in kfs], "thumbs": db.thumbnails([kid for kid, _ in kfs]),
                         "model": model}
            else:
                older = {ns for _, ns in older_kf}
                revisits = revisit_stamps({ns: gt[ns][1] for ns in today}, {ns: gt[ns][1] for ns in older},
                                          args.gt_dist, args.gt_yaw)
                q_ns = [db.record(kid).stamp_ns for kid in today_ids]
                r_ns = [ns for _, ns in older_kf]
                q_desc = embed(prev_model, db.thumbnails(today_ids)) if today_ids else np.zeros((0, 1))
                r_desc = embed(prev_model, db.thumbnails([kid for kid, _ in older_kf])) if older_kf else np.zeros((0, 1))
                app = cross_session_recall(q_desc, [gt[n][1] for n in q_ns], r_desc, [gt[n][1] for n in r_ns],
                                           top_k, args.gt_dist, args.gt_yaw)
                matches = res.matches[name]
                ver = verified_loops(matches, gt, today, older, revisits, args.gt_dist, args.gt_yaw)
                prox = res.proximity.get(name) or None
                bench_tie = tie_in_index(today, matches, older)
                tie = tie_in(prox, bench_tie)
                traj = res.backend.get(bname)
                ate_opt, ate_odom = (anchored_ate(traj[0], traj[1], traj[2], gt, session_stamps[0], today)
                                     if traj is not None else (NAN, NAN))
                within = within_session_precision(matches, gt, today, args.gt_dist, args.gt_yaw)
                until = tie["keyframes_until_tie_in"] if tie["tied_in"] else None
                after = revisits_after_tie_in(today, revisits, until)
                ver_after = verified_loops(matches, gt, today, older, after, args.gt_dist, args.gt_yaw)["all"]
                inputs = res.inputs.get(name, {})
                sessions.append({
                    "session": k + 1, "environment": args.sessions[k], "keyframes": len(today),
                    "older_keyframes": len(older), "revisits": len(revisits),
                    "model_version_start": prev_version, "model_version_end": version, "top_k": top_k,
                    "appearance_r1": app["recall_at_1"], "appearance_rk": app["recall_at_k"],
                    "appearance_revisits": app["revisits"],
                    **tie, "tie_in_bench": bench_tie, "proximity_status": prox,
                    "verification_status": res.verification.get(name) or None,
                    "revisits_before_first_loop": revisits_before(today, revisits, bench_tie),
                    "revisits_before_tie_in": revisits_before(today, revisits, until),
                    "verified_recall": ver["all"]["recall"], "verified_precision": ver["all"]["precision"],
                    # the target's "after tie-in": revisits among the keyframes from the tie-in on
                    "verified_recall_after_tie_in": ver_after["recall"], "revisits_after_tie_in": len(after),
                    "verified_pose_ok": ver["all"]["pose_ok"], "verified": ver,
                    "within_session_precision": within["precision"], "within_session_verified": within["verified"],
                    "anchored_ate_opt": ate_opt, "anchored_ate_odom": ate_odom,
                    "images": inputs.get("images"), "images_dropped": images_dropped(inputs),
                    # lost before the node (DDS, a starved player): what the dropped counters cannot see
                    "images_missing": len(bags[k][1][0]) - int(inputs.get("images", 0) or 0),
                    "dropped": {k2: v for k2, v in inputs.items() if k2.startswith("dropped.")},
                    "backend": {k2: res.backend_status.get(bname, {}).get(k2)
                                for k2 in ("session_keyframes_loaded", "graph_keyframes", "loops_added",
                                           "loops_held", "segments")},
                    "cpu_s": res.cpu_s.get(name),
                })
        finally:
            db.close_store()
        prev_model, prev_version = model, version
    # forgetting: the first session's keyframes among themselves, the node's temporal exclusion
    excl_s, excl_n = float(pre["retrieval.exclude_recent_s"]), int(pre["retrieval.exclude_recent_keyframes"])
    env = args.sessions[0]
    kf1 = [(ns, env, gt[ns][1]) for ns in first["stamps"]]

    def r1(model):
        got = retrieval_recall(kf1, embed(model, first["thumbs"]), top_k, float(pre["retrieval.min_similarity"]),
                               args.gt_dist, args.gt_yaw, excl_s, excl_n).get(env, {})
        return got.get("recall_at_1", NAN), got.get("revisits", 0)
    r_first, n_rev = r1(first["model"])
    r_final, _ = r1(prev_model)
    return {"sessions": sessions, "forgetting": {"r1_first_model": r_first, "r1_final_model": r_final,
                                                 "revisits": n_rev, "keyframes": len(kf1),
                                                 "exclude_recent_s": excl_s, "exclude_recent_keyframes": excl_n}}


def run_seed(seed: int, args, log) -> dict:
    from airloop_ros.replay.bag_replay import render_bag
    from bags_tools.synth.world import DEFAULT_START_STAMP

    t0 = time.monotonic()
    with work_folder("bench_sessions", seed, args.keep, log) as work:
        bags = []
        for k, env in enumerate(args.sessions):
            bag = work / f"bag_s{k + 1}"
            # each session starts a day after the previous one (a real clock moves on)
            bags.append((bag, render_bag(bag, seed, [env], args.frames, start_stamp=DEFAULT_START_STAMP + k * DAY_S)))
        log(f"[seed {seed}] {len(bags)} bags rendered in {time.monotonic() - t0:.0f} s")
        row = {"seed": seed}
        for kind in KINDS + ((IDLE,) if args.idle_steps else ()):
            results, dirs = run_chain(kind, args, bags, work, lambda s: log(f"[seed {seed}] {s}"))
            row[kind] = score_chain(kind, args, bags, results, dirs)
        row["wall_s"] = round(time.monotonic() - t0, 1)
        return row


def main(argv=None) -> int:
    args = parse_args(argv)
    domain = own_ros_domain(keep_set=True)
    from airloop_ros.settings import read_params_file

    top_k = int(read_params_file(args.params_file)["verification.top_k"])

    def log(s):
        print(s, flush=True)
    load = os.getloadavg()
    log(f"load average at start: {load}; ROS_DOMAIN_ID {domain}")
    t0 = time.monotonic()
    rows = []
    out = {"args": {k: v for k, v in vars(args).items()}, "load_average_start": list(load)}
    for seed in args.seeds:
        rows.append(run_seed(seed, args, log))
        log(f"[seed {seed}] done in {rows[-1]['wall_s']} s")
        # after every seed: a long run killed later keeps what it measured
        out.update(summary=summarise(rows), seeds=rows, wall_s={str(r["seed"]): r["wall_s"] for r in rows},
                   total_wall_s=round(time.monotonic() - t0, 1))
        write_json(args.json, jsonable(out), allow_nan=False)
    print("\n" + format_table(out["summary"], top_k))
    print(f"\nwall time per seed: {out['wall_s']} s; results in {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
