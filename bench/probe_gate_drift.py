"""Does a trained model's similarity scale still fit the fixed gate for other environments?

Reads the states that ``python -m bench.sessions --keep`` left in a seed's work folder. For each node
kind it takes the model that started session ``--session`` (the state saved at the end of the session
before it), then embeds the world seed's first session and that later session as ``bench.sessions``
does: every other frame, thumbnails through the frozen trunk. For today's frames that truly revisit the
first session, it prints the median of their best similarity to the first session and the share at or
above ``--gate`` (the node's ``retrieval.min_similarity_other_environment``; below it, no candidate from
another environment reaches the verifier before the tie-in). The first session against itself (each
frame's nearest other frame) is the control, on the same scale.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.probe_gate_drift --work /tmp/bench_sessions_62_XXXX --seed 62 \\
        [--sessions meadow_summer meadow_night] [--session 2] [--frames 400] [--gate 0.7]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from airloop_core.groundtruth import same_place
from airloop_ros.replay.scoring import GT_DIST_M, GT_YAW_DEG
from bench.sessions import embed, load_state, node_params
from bench.sessions_summary import KINDS


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.probe_gate_drift", description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="a seed's work folder kept by bench.sessions --keep")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--sessions", nargs="+", default=["meadow_summer", "meadow_night"])
    ap.add_argument("--session", type=int, default=2, help="1-based: the later session whose start model is probed")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--gate", type=float, default=0.7)
    args = ap.parse_args(argv)
    if not 2 <= args.session <= len(args.sessions):
        ap.error(f"--session: 2..{len(args.sessions)}, got {args.session}")
    import cv2

    from airloop_ros.replay.bag_replay import PRESET
    from airloop_ros.storage.database.thumbnails import decode_thumbnail, encode_thumbnail
    from bags_tools.synth import world

    p = node_params(PRESET)
    hw = (p["model.input_height"], p["model.input_width"])

    def frames(env, model, start):
        recs = list(world.generate(args.seed, [env], args.frames, start_stamp=start))[::2]
        thumbs = np.stack([decode_thumbnail(encode_thumbnail(cv2.resize(r.image, hw[::-1], interpolation=cv2.INTER_AREA),
                                                             p["reembed.thumbnail_quality"])) for r in recs])
        return np.array([r.pose for r in recs]), embed(model, thumbs)

    print(f"| node | model version | {args.sessions[args.session - 1]} revisit frames | best similarity to "
          f"{args.sessions[0]}, median | share >= {args.gate} | control: {args.sessions[0]} to itself, median |")
    print("|---|---|---|---|---|---|")
    for kind in KINDS:
        state = args.work / f"airloop_{kind}_s{args.session - 1}" / f"airloop_{kind}.ckpt"
        if not state.exists():
            ap.error(f"--work: no state {state} (run bench.sessions with --keep and these --sessions)")
        model, version, _ = load_state(state, p)
        db_poses, db = frames(args.sessions[0], model, 0.0)
        q_poses, q = frames(args.sessions[args.session - 1], model, 2e9)
        revisit = np.array([same_place(qp, db_poses, GT_DIST_M, GT_YAW_DEG).any() for qp in q_poses])
        best = (q @ db.T).max(1)[revisit]
        control = np.sort(db @ db.T, 1)[:, -2]
        share = float((best >= args.gate).mean()) if len(best) else float("nan")
        median = float(np.median(best)) if len(best) else float("nan")
        print(f"| {kind} | {version} | {int(revisit.sum())} | {median:.3f} | {share:.2f} | "
              f"{float(np.median(control)):.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
