"""Where the similarity gate cuts true revisits across conditions: top-1 similarity, right vs wrong place.

For validation world seeds (never the benchmark's test seeds), the first session's keyframes (every
other frame of ``--first``) form the database; every other frame of each later condition queries it
with the node's starting model (the synthetic preset's, as ``bench.sessions`` embeds: thumbnails
through the frozen trunk). Per condition it prints, for the queries that truly revisit a database
place, the share whose top-1 is right, and for each candidate gate the share of those right top-1s
that pass it against the share of wrong top-1s that pass it (what the verifier would then work on).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.probe_cross_gate --seeds 61 62 [--frames 400]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from airloop_core.groundtruth import same_place
from airloop_ros.replay.scoring import GT_DIST_M, GT_YAW_DEG
from bags_tools.synth import world
from bench.sessions import embed, node_params


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.probe_cross_gate", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[61, 62])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--first", default="meadow_summer")
    ap.add_argument("--later", nargs="+", default=["meadow_winter", "meadow_fog", "meadow_night", "meadow_dense_fog"])
    ap.add_argument("--gates", type=float, nargs="+", default=[0.8, 0.7, 0.6, 0.5, 0.4])
    args = ap.parse_args(argv)
    import cv2

    from airloop_ros.replay.bag_replay import PRESET
    from airloop_ros.storage.database.thumbnails import decode_thumbnail, encode_thumbnail
    from airloop_ros.pipeline.training.learner_setup import learner_from_params

    p = node_params(PRESET)
    model, _ = learner_from_params(p).snapshot_model()
    hw = (p["model.input_height"], p["model.input_width"])

    def frames(seed, env):
        recs = list(world.generate(seed, [env], args.frames))[::2]
        imgs = np.stack([decode_thumbnail(encode_thumbnail(cv2.resize(r.image, hw[::-1], interpolation=cv2.INTER_AREA),
                                                           p["reembed.thumbnail_quality"])) for r in recs])
        return embed(model, imgs), np.array([r.pose for r in recs])

    print("| seed | condition | revisits | top-1 right | " + " | ".join(f"gate {g}: right / wrong pass" for g in args.gates) + " |")
    print("|---|---|---|---|" + "---|" * len(args.gates))
    for seed in args.seeds:
        db, db_poses = frames(seed, args.first)
        for env in args.later:
            q, q_poses = frames(seed, env)
            sims = q @ db.T
            top = sims.argmax(1)
            revisit = np.array([same_place(qp, db_poses, GT_DIST_M, GT_YAW_DEG).any() for qp in q_poses])
            right = np.array([bool(same_place(q_poses[i], db_poses[top[i]], GT_DIST_M, GT_YAW_DEG)) for i in range(len(q))])
            s1 = sims[np.arange(len(q)), top]
            cells = []
            for g in args.gates:
                rp = (right & revisit & (s1 >= g)).sum() / max((right & revisit).sum(), 1)
                wp = (~right & (s1 >= g)).sum() / max((~right).sum(), 1)
                cells.append(f"{rp:.2f} / {wp:.2f}")
            print(f"| {seed} | {env} | {revisit.sum()} | {(right & revisit).sum() / max(revisit.sum(), 1):.2f} | "
                  + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
