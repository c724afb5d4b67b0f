"""Can the geometric verifier match the meadow across conditions? Summer keyframes vs winter, fog, night.

For world seed ``--seed``: every 2nd of the first ``--frames`` summer frames is a map keyframe; every
6th frame of each other meadow environment (the same layout, another condition) whose ground-truth
pose is within ``--max-dist`` m and ``--max-yaw`` deg of a map keyframe is verified against that
keyframe (RGB-D, the node's verifier with its defaults, features ``--features``). Printed per
condition: pairs, the verifier's outcome counts (accepted or the rejection reason) and how many
accepted pairs are within 0.5 m of the ground-truth relative pose. meadow_summer against itself (a
later stretch) is the control.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_cross_condition.py [--seed 5] [--features orb|sift]
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from airloop_core.geometry import relative_pose  # noqa: E402
from airloop_core.groundtruth import pose_differences  # noqa: E402
from airloop_core.verification.features import FeatureConfig, FeatureExtractor  # noqa: E402
from airloop_core.verification.verifier import Verifier  # noqa: E402
from bags_tools.synth import world  # noqa: E402

CONDITIONS = ("meadow_summer", "meadow_fog", "meadow_night", "meadow_winter")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--features", choices=("orb", "sift"), default="orb")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--max-dist", type=float, default=1.5)
    ap.add_argument("--max-yaw", type=float, default=20.0)
    args = ap.parse_args(argv)
    fx, ver = FeatureExtractor(FeatureConfig(kind=args.features)), Verifier()
    keyframes = list(world.generate(args.seed, ["meadow_summer"], args.frames))[::2]
    feats = [fx.extract(r.image, r.depth) for r in keyframes]
    poses = np.array([r.pose for r in keyframes])
    for cond in CONDITIONS:
        outcomes, pairs, correct = collections.Counter(), 0, 0
        for r in list(world.generate(args.seed, [cond], args.frames, start_stamp=2e9))[1::6]:
            d, dyaw = pose_differences(poses, r.pose)
            m = int(np.argmin(d + 0.05 * dyaw))
            if d[m] > args.max_dist or dyaw[m] > args.max_yaw:
                continue
            pairs += 1
            res = ver.verify(fx.extract(r.image, r.depth), feats[m], keyframes[m].K)
            outcomes["accepted" if res.accepted else res.reason] += 1
            if res.accepted:
                gt = relative_pose(keyframes[m].pose, r.pose)
                correct += int(np.linalg.norm(res.pose7[:3] - gt[:3]) < 0.5)
        print(f"{cond} ({args.features}): pairs {pairs}, {dict(outcomes)}, correct {correct}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
