"""What training needs of an older session's keyframe: its stored thumbnail, in bytes, per condition.

Cross-session positives (``training.cross_session_positives``) train on an older keyframe's JPEG
thumbnail at the model's input size, kept in the keyframe store (``reembed.enabled``). This prints
the mean bytes per keyframe per environment of the synthetic world and what 10^5 keyframes take.

    .venv/bin/python -m bench.bench_thumbnails [--seed 3] [--frames 60] [--quality 90]
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from airloop_ros.storage.database.thumbnails import encode_thumbnail
from airloop_ros.settings import defaults
from bags_tools.synth import world


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_thumbnails", description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--quality", type=int, default=defaults()["reembed.thumbnail_quality"])
    ap.add_argument("--envs", nargs="+", default=["meadow_summer", "meadow_winter", "meadow_fog", "meadow_night",
                                                  "meadow_dense_fog", "city", "forest"])
    args = ap.parse_args(argv)
    p = defaults()
    hw = (p["model.input_height"], p["model.input_width"])
    print(f"| environment | mean bytes / keyframe ({hw[0]}x{hw[1]}, JPEG q{args.quality}) | per 10^5 keyframes |")
    print("|---|---|---|")
    for env in args.envs:
        sizes = [len(encode_thumbnail(cv2.resize(r.image, hw[::-1], interpolation=cv2.INTER_AREA), args.quality))
                 for r in list(world.generate(args.seed, [env], args.frames))[::3]]
        print(f"| {env} | {np.mean(sizes):.0f} | {np.mean(sizes) * 1e5 / 2**20:.0f} MiB |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
