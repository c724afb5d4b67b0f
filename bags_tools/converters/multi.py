"""Several environments -> one bag, in a given order (the lifelong stream).

Each part is a spec string ``"KIND ARGS..."`` (shell-quoted, parsed with the
converter's own arguments), or a (kind, kwargs) pair in Python:

    nordland ROOT --seasons summer --limit 300
    tartanair TRAJ --env office2
    robotcar RUN --images stereo/centre --demosaic gbrg
    folder IMAGES POSES.txt --match timestamp
    ros1 BAG --image-topic /camera/fisheye1/image_raw
    bag EXISTING_ROS2_BAG [--env NAME] [--start/--step/--limit]

A ``bag`` part is re-read with :func:`bags_tools.frames.read_frames` (its
environment names are kept unless ``--env`` renames them all).

Mono images (e.g. a T265 fisheye) are expanded to 3-channel RGB so that all
parts share one encoding; ``resize`` brings parts of different sizes to one.

Stamps are made monotonic: the first part keeps its own stamps; every later
part is shifted as a whole so that its first frame comes ``gap`` seconds after
the previous part's last frame (relative timing inside a part is kept).
"""

from __future__ import annotations

import argparse

import shlex

import numpy as np

from bags_tools.bag_reader import open_reader
from bags_tools.bag_writer import check_output
from bags_tools.frames import pick_image_topic, read_frames
from bags_tools.converters import common
from bags_tools.typestore import ns_to_stamp, stamp_to_ns
from bags_tools.converters.common import RaisingParser, RecordStream, SpecError, write_and_report

NAME = "multi"


def _converters():
    from bags_tools.converters import folder, nordland, robotcar, ros1, tartanair

    return {m.NAME: m for m in (nordland, robotcar, tartanair, folder, ros1)}


def _bag_part(path, *, env: str | None = None, start: int = 0, step: int = 1,
              limit: int | None = None) -> RecordStream:
    with open_reader(path) as r:  # validates the bag now, before any output exists
        topic = pick_image_topic(r, None, None)
        n = sum(c.msgcount for c in r.connections if c.topic == topic)
    keep = set(common.select(range(n), start, step, limit))
    if not keep:
        raise ValueError(f"frame selection is empty ({n} frames in {path})")

    def gen():
        for k, rec in enumerate(read_frames(path, image_topic=topic)):
            if k in keep:
                if env is not None:
                    rec.env = env
                yield rec

    return RecordStream(gen(), len(keep))


def _add_bag_arguments(p) -> None:
    p.add_argument("bag", help="existing ROS 2 bag folder")
    p.add_argument("--env", default=None, help="rename all its environments")
    common.add_selection_args(p)


def parse_spec(spec: str) -> RecordStream:
    """Records of one ``"KIND ARGS..."`` spec (see module doc)."""
    try:
        words = shlex.split(spec)
    except ValueError as e:
        raise SpecError(f"cannot parse spec {spec!r}: {e}") from None
    if not words:
        raise SpecError("empty spec")
    kind, rest = words[0], words[1:]
    convs = _converters()
    if kind == "bag":
        p = RaisingParser(prog="spec 'bag'", add_help=False)
        _add_bag_arguments(p)
        a = p.parse_args(rest)
        return _bag_part(a.bag, env=a.env, start=a.start, step=a.step, limit=a.limit)
    if kind not in convs:
        raise SpecError(f"unknown spec kind {kind!r} in {spec!r}; choose from {sorted([*convs, 'bag'])}")
    p = RaisingParser(prog=f"spec '{kind}'", add_help=False)
    convs[kind].add_input_arguments(p)
    return convs[kind].records_from_args(p.parse_args(rest))


def _resized(rec, size):
    """The record with image (INTER_AREA), depth (nearest) and K brought to ``size`` (W, H)."""
    h, w = rec.image.shape[:2]
    if (w, h) == tuple(size):
        return rec
    rec.image = common.resize_image(rec.image, size)
    if rec.depth is not None:
        rec.depth = common.resize_depth(rec.depth, size)
    if rec.K is not None:
        rec.K = common.scale_K(rec.K, (w, h), size)
    return rec


def iter_records(parts, *, gap: float = 1.0, resize: tuple[int, int] | None = None) -> RecordStream:
    """One stream of all parts in order, stamps shifted to be monotonic (module doc).

    ``parts``: spec strings, ``(kind, kwargs)`` pairs (kind ``'bag'`` or a converter
    name; kwargs of its ``iter_records``; positional paths as ``path`` /
    ``poses``), or ready iterables of FrameRecords. All parts are validated now.
    ``resize`` (W, H) brings every part to one image size (K scaled, depth nearest).
    """
    if not (gap > 0):
        raise ValueError(f"gap must be > 0 s, got {gap}")
    streams = []
    convs = _converters()
    for part in parts:
        if isinstance(part, str):
            streams.append(parse_spec(part))
        elif isinstance(part, tuple) and len(part) == 2 and isinstance(part[0], str):
            kind, kw = part[0], dict(part[1])
            if kind == "bag":
                streams.append(_bag_part(kw.pop("path"), **kw))
            elif kind in convs:
                path = kw.pop("path")
                args = (path, kw.pop("poses")) if kind == "folder" else (path,)
                streams.append(convs[kind].iter_records(*args, **kw))
            else:
                raise ValueError(f"unknown part kind {kind!r}; choose from {sorted([*convs, 'bag'])}")
        else:
            streams.append(part)
    if not streams:
        raise ValueError("multi needs at least one part")
    totals = [getattr(s, "total", None) for s in streams]
    total = None if any(t is None for t in totals) else sum(totals)

    gap_ns = stamp_to_ns(gap)

    def gen():
        last = None  # integer ns: shifting epoch-sized float stamps would lose precision
        for k, s in enumerate(streams):
            shift = None
            for rec in s:
                ns = stamp_to_ns(rec.stamp)
                if shift is None:
                    shift = 0 if last is None else last + gap_ns - ns
                ns += shift
                if last is not None and ns <= last:
                    raise ValueError(
                        f"part {k + 1} ({rec.env!r}): stamps must increase within a part "
                        f"(frame {rec.index} at {ns / 1e9} s)"
                    )
                if shift:
                    rec.stamp = ns_to_stamp(ns)
                last = ns
                if rec.image.ndim == 2:
                    rec.image = np.repeat(rec.image[:, :, None], 3, axis=2)
                yield rec if resize is None else _resized(rec, resize)

    return RecordStream(gen(), total)


def add_parser(subparsers):
    p = subparsers.add_parser(
        NAME, help="several environments -> one bag (lifelong stream)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog='example: airloop-bags convert multi OUT "nordland ROOT --seasons summer --limit 50" '
               '"nordland ROOT --seasons winter --limit 50"',
    )
    p.add_argument("out", help="output rosbag2 folder (must not exist unless --overwrite)")
    p.add_argument("specs", nargs="+", metavar="SPEC", help='one part, quoted: "KIND ARGS..."')
    p.add_argument("--gap", type=float, default=1.0, help="seconds between two parts")
    p.add_argument("--resize", default=None, help="WIDTHxHEIGHT for every part (parts may differ)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    p.add_argument("--compressed", choices=("png", "jpeg"), default=None,
                   help="write sensor_msgs/CompressedImage instead of Image")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    def run(a):
        check_output(a.out, a.overwrite)
        return write_and_report(iter_records(a.specs, gap=a.gap, resize=common.parse_size(a.resize)), a)

    p.set_defaults(func=run)
    return p


__all__ = ["iter_records", "parse_spec", "add_parser", "SpecError"]
