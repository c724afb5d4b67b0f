"""``airloop-bags synth``: write the procedural multi-environment world to a bag.

    airloop-bags synth OUT [--seed 0] [--envs meadow_summer,city] [--frames-per-env 500]
                           [--size 120x160] [--rate 10] [--odom-noise 1.0] [--overwrite]
                           [--compressed [png|jpeg]]
    airloop-bags synth --list
"""

from __future__ import annotations

import argparse
import sys

from ..arguments import non_negative_number
from . import world


def parse_size(text: str) -> tuple[int, int]:
    """'120x160' -> (120, 160): HEIGHTxWIDTH."""
    parts = str(text).lower().split("x")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be HEIGHTxWIDTH, e.g. 120x160, got {text!r}") from None
    if h < 8 or w < 8:
        raise argparse.ArgumentTypeError(f"size must be at least 8x8 pixels, got {text!r}")
    return h, w


def parse_envs(text: str) -> list[str]:
    names = [n.strip() for n in str(text).split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("--envs needs at least one environment name")
    unknown = [n for n in names if n not in world.ENVIRONMENTS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown environment(s) {', '.join(unknown)}; available: {', '.join(world.ENVIRONMENTS)}")
    return names


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register the ``synth`` subcommand (handler: :func:`run`)."""
    p = subparsers.add_parser(
        "synth", help="write the built-in procedural multi-environment world to a bag",
        description="Render the procedural world (deterministic from --seed) into a ROS 2 MCAP bag "
                    "with images, depth, camera info (camera_optical_frame), drifting odometry of base_link "
                    "(/odom), exact ground-truth poses (/ground_truth/pose), the camera's mount (/tf_static) "
                    "and environment switches.")
    p.add_argument("out", nargs="?", default=None, help="output rosbag2 folder (or --out)")
    p.add_argument("--out", dest="out_opt", default=None, metavar="OUT", help="output rosbag2 folder")
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--envs", type=parse_envs, default=None,
                   help=f"comma-separated environments (default: {','.join(world.DEFAULT_ENVIRONMENTS)}; "
                        f"also {','.join(n for n in world.ENVIRONMENTS if n not in world.DEFAULT_ENVIRONMENTS)})")
    p.add_argument("--frames-per-env", type=int, default=world.DEFAULT_FRAMES_PER_ENV,
                   help=f"frames per environment (default {world.DEFAULT_FRAMES_PER_ENV})")
    p.add_argument("--size", type=parse_size, default=world.DEFAULT_SIZE, metavar="HxW",
                   help="image size HEIGHTxWIDTH (default 120x160)")
    p.add_argument("--rate", type=float, default=world.DEFAULT_RATE_HZ, help="frame rate of the stamps, Hz")
    p.add_argument("--start-stamp", type=float, default=world.DEFAULT_START_STAMP,
                   help="stamp of the first frame, s")
    p.add_argument("--odom-noise", type=non_negative_number, default=1.0, metavar="SCALE",
                   help="scale of the odometry drift model (bags_tools/synth/odometry.py): 1 = default drift "
                        "(metres over a few hundred metres), 0 = perfect odometry equal to the ground truth")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    p.add_argument("--compressed", nargs="?", const="png", choices=("png", "jpeg"), default=None,
                   help="write CompressedImage (png when given alone) instead of raw images")
    p.add_argument("--list", action="store_true", help="list the environments and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    if args.list:
        for name, spec in world.ENVIRONMENTS.items():
            c = spec.condition
            fog = f", fog {c.fog_m:g} m" if c.fog_m else ""
            print(f"{name}: place {spec.place}, {c.season}, {c.light}{fog}")
        return 0
    if args.out and args.out_opt and args.out != args.out_opt:
        raise ValueError(f"two different outputs given: {args.out} and --out {args.out_opt}")
    out = args.out or args.out_opt
    if not out:
        raise ValueError("synth needs an output bag folder (OUT or --out)")
    from bags_tools import frames as bag_frames  # the writer is only needed when writing

    names = world.resolve_environments(args.envs)
    records = world.generate(args.seed, names, args.frames_per_env, args.size, args.rate, args.start_stamp,
                             odom_noise=args.odom_noise)
    counts = bag_frames.write_bag(records, out, overwrite=args.overwrite, compressed=args.compressed or False,
                                  total=len(names) * args.frames_per_env, desc="synth")
    total = sum(counts.values())
    print(f"wrote {out}: {len(names)} environments x {args.frames_per_env} frames, {total} messages "
          f"({', '.join(f'{t} {n}' for t, n in sorted(counts.items()))})", file=sys.stderr)
    return 0
