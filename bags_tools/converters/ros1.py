"""ROS 1 bag (image + odometry topics) -> ROS 2 Jazzy MCAP bag.

Input: any ROS 1 ``.bag`` readable by rosbags' AnyReader, e.g. a RealSense
T265 recording with ``/camera/fisheye1/image_raw`` (sensor_msgs/Image mono8)
and ``/camera/odom/sample`` (nav_msgs/Odometry).

Two ways in:

- :func:`convert_bag` (the CLI) copies messages through with rosbags' own
  ROS 1 -> CDR conversion (what ``rosbags-convert`` does for a type whose wire
  format is the same in both: ROS 1 ``Header.seq`` is dropped, field names may
  differ in case, CameraInfo ``K`` -> ``k``), keeping topic names, bag log
  times, header stamps, encodings (mono8 stays mono8) and pixel bytes. A type
  whose ROS 1 fields differ from Jazzy's is refused: rosbags would migrate it
  by filling the missing fields with defaults, which would invent data.
  Latched ROS 1 topics are recorded with a latched (transient-local) QoS.
  Selected by default: all sensor_msgs/Image, CompressedImage, CameraInfo and
  nav_msgs/Odometry topics (``topics=`` picks others; types unknown to Jazzy
  are refused). One /airloop/environment String (``env``, default the bag's
  file stem) is written at the first message's time.
- :func:`iter_records` yields FrameRecords of one image topic with the
  odometry pose interpolated at each image's header stamp (linear position,
  slerp; None outside the odometry span), for ``multi`` streams.
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.convert.converter import is_same_wireformat

from bags_tools import typestore as ts
from bags_tools.bag_reader import open_anyreader
from bags_tools.bag_writer import LATCHED_QOS, BagWriter, check_output
from bags_tools.converters.common import (
    RecordStream,
    add_selection_args,
    poses_at,
    require_file,
    select,
)
from bags_tools.progress import progress, summary_line
from bags_tools.records import TOPIC_ENVIRONMENT, FrameRecord

NAME = "ros1"
DEFAULT_TYPES = (ts.IMAGE, ts.COMPRESSED_IMAGE, ts.CAMERA_INFO, ts.ODOMETRY)


def _open(path) -> AnyReader:
    p = require_file(path, "ROS 1 bag")
    reader = open_anyreader(p, "ROS 1 bag")
    if reader.is2:
        reader.close()
        raise ValueError(f"{p} is a ROS 2 bag, not ROS 1 (it can be used as it is)")
    return reader


def cdr_converter(reader: AnyReader, msgtype: str):
    """``raw ROS 1 bytes -> Jazzy CDR bytes`` for ``msgtype`` (rosbags' conversion; see module doc)."""
    store = ts.jazzy()
    if msgtype not in store.fielddefs:
        raise KeyError(f"message type {msgtype} is not a ROS 2 Jazzy type")
    if not is_same_wireformat(reader.typestore, store, msgtype, msgtype):
        raise ValueError(f"ROS 1 {msgtype} has other fields than the Jazzy type; it cannot be copied "
                         "through without inventing values (leave the topic out)")
    return partial(store.ros1_to_cdr, typename=msgtype)


def select_connections(reader: AnyReader, topics=None):
    if topics:
        wanted = list(topics)
        have = {c.topic: c for c in reader.connections}
        missing = [t for t in wanted if t not in have]
        if missing:
            raise KeyError(f"topic(s) {missing} not in ROS 1 bag (topics: {sorted(have)})")
        conns = [c for c in reader.connections if c.topic in set(wanted)]
        for c in conns:
            if c.msgtype not in ts.jazzy().fielddefs:
                raise KeyError(f"topic {c.topic} has type {c.msgtype}, which ROS 2 Jazzy does not know")
        return conns
    conns = [c for c in reader.connections if c.msgtype in DEFAULT_TYPES]
    if not conns:
        raise ValueError(
            "ROS 1 bag has no image / camera_info / odometry topics "
            f"(topics: {sorted({c.topic: c.msgtype for c in reader.connections}.items())})"
        )
    return conns


def convert_bag(src, out, *, topics=None, env: str | None = None, overwrite: bool = False,
                quiet: bool | None = None, env_topic: str = TOPIC_ENVIRONMENT) -> dict[str, int]:
    """Copy the selected topics of ROS 1 bag ``src`` into a new MCAP bag ``out``."""
    check_output(out, overwrite)
    reader = _open(src)
    try:
        conns = select_connections(reader, topics)
        total = sum(c.msgcount for c in conns)
        name = env or Path(src).stem
        convert = {c.msgtype: cdr_converter(reader, c.msgtype) for c in conns}
        latched = {c.topic: LATCHED_QOS for c in conns if getattr(c.ext, "latching", 0)}
        if env_topic:
            latched[env_topic] = LATCHED_QOS
        with BagWriter(out, overwrite=overwrite, qos=latched) as bag:
            first = True
            try:
                for conn, t, raw in progress(reader.messages(connections=conns), total=total,
                                             desc="converting", quiet=quiet):
                    if first and env_topic:
                        bag.write(env_topic, ts.STRING, t, ts.string_msg(name))
                        first = False
                    try:
                        cdr = convert[conn.msgtype](raw)
                    except Exception as e:  # noqa: BLE001 - a message that does not parse
                        raise ValueError(f"corrupt message on {conn.topic} in ROS 1 bag {src}: {e}") from None
                    bag.write_cdr(conn.topic, conn.msgtype, t, cdr)
            except AnyReaderError as e:
                raise ValueError(f"corrupt ROS 1 bag {src}: {e}") from None
            if first:
                raise ValueError(f"ROS 1 bag {src} has no messages on the selected topics")
            return dict(bag.counts)
    finally:
        reader.close()


def iter_records(path, *, image_topic: str | None = None, odom_topic: str | None = None,
                 env: str | None = None, start: int = 0, step: int = 1,
                 limit: int | None = None) -> RecordStream:
    """FrameRecords of one image topic, posed from odometry (see module doc)."""
    reader = _open(path)
    try:
        by_type: dict[str, list[str]] = {}
        for c in reader.connections:
            by_type.setdefault(c.msgtype, []).append(c.topic)
        images = by_type.get(ts.IMAGE, []) + by_type.get(ts.COMPRESSED_IMAGE, [])
        if image_topic is None:
            if len(images) != 1:
                raise KeyError(f"choose an image topic (--image-topic) among {images or 'none'}")
            image_topic = images[0]
        elif image_topic not in images:
            raise KeyError(f"image topic {image_topic} not in ROS 1 bag (image topics: {images})")
        odoms = by_type.get(ts.ODOMETRY, [])
        if odom_topic is None and len(odoms) > 1:
            raise KeyError(f"choose an odometry topic (--odom-topic) among {odoms}")
        if odom_topic is None:
            odom_topic = odoms[0] if odoms else None
        elif odom_topic not in odoms:
            raise KeyError(f"odometry topic {odom_topic} not in ROS 1 bag (odometry topics: {odoms})")
        track = []
        if odom_topic:
            oc = [c for c in reader.connections if c.topic == odom_topic]
            for c, _, raw in reader.messages(connections=oc):
                m = reader.deserialize(raw, c.msgtype)
                track.append((ts.time_ns(m.header.stamp), ts.pose_from_msg(m.pose.pose)))
        ic = [c for c in reader.connections if c.topic == image_topic]
        n_images = sum(c.msgcount for c in ic)
    except BaseException:
        reader.close()
        raise
    chosen = set(select(range(n_images), start, step, limit))
    if not chosen:
        reader.close()
        raise ValueError(f"frame selection is empty ({n_images} images on {image_topic})")
    track.sort(key=lambda x: x[0])
    # Keep strictly increasing odometry stamps (drop exact duplicates).
    dedup = [x for k, x in enumerate(track) if k == 0 or x[0] > track[k - 1][0]]
    t0 = dedup[0][0] if dedup else 0
    track_t = np.array([(x[0] - t0) / 1e9 for x in dedup])
    track_p = np.array([x[1] for x in dedup]).reshape(-1, 7)
    name = env or Path(path).stem

    def gen():
        try:
            for k, (c, _, raw) in enumerate(reader.messages(connections=ic)):
                if k not in chosen:
                    continue
                m = reader.deserialize(raw, c.msgtype)
                ns = ts.time_ns(m.header.stamp)
                # ROS 1 images have the same field names: the one decoder reads them as they are.
                img = ts.image_from_msg(m) if c.msgtype == ts.IMAGE else ts.compressed_image_from_msg(m)
                pose = poses_at([(ns - t0) / 1e9], track_t, track_p)[0] if dedup else None
                yield FrameRecord(stamp=ts.ns_to_stamp(ns), env=name, image=img, index=k, pose=pose,
                                  frame_id=m.header.frame_id or "camera")
        finally:
            reader.close()

    return RecordStream(gen(), len(chosen))


def add_input_arguments(p) -> None:
    """Arguments for a ros1 spec inside ``convert multi`` (FrameRecord path)."""
    p.add_argument("bag", help="ROS 1 .bag file")
    p.add_argument("--image-topic", default=None, help="image topic (needed when there are several)")
    p.add_argument("--odom-topic", default=None, help="odometry topic")
    p.add_argument("--env", default=None, help="environment name (default: bag file stem)")
    add_selection_args(p)


def records_from_args(a) -> RecordStream:
    return iter_records(a.bag, image_topic=a.image_topic, odom_topic=a.odom_topic, env=a.env,
                        start=a.start, step=a.step, limit=a.limit)


def _run(a):
    counts = convert_bag(a.bag, a.out, topics=a.topics or None, env=a.env, overwrite=a.overwrite,
                         quiet=a.quiet)
    print(summary_line(a.out, counts), file=sys.stdout)
    return counts


def add_parser(subparsers):
    p = subparsers.add_parser(NAME, help="ROS 1 bag -> ROS 2 MCAP bag (messages copied through)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", help="ROS 1 .bag file")
    p.add_argument("out", help="output rosbag2 folder (must not exist unless --overwrite)")
    p.add_argument("--topic", dest="topics", action="append", default=[],
                   help="copy this topic (repeatable; default: all image, camera_info, odometry topics)")
    p.add_argument("--env", default=None, help="environment name (default: bag file stem)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    return p
