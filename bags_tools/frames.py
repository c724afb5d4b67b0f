"""FrameRecords <-> bag messages: the topic layout of the project's bags, written and re-assembled.

Layout of a written bag (:func:`write_bag`), per frame at the frame's stamp ``t``
(bag log time = message header stamp = ``t``):

- /airloop/environment: std_msgs/String (the env name), at the first frame of each
  env; recorded with a latched (transient-local) offered QoS, as ``play`` publishes it
- /camera/camera_info: sensor_msgs/CameraInfo, when the frame has ``K``
- /camera/image_raw: sensor_msgs/Image rgb8 ((H, W, 3)) or mono8 ((H, W)), or with
  ``compressed=`` /camera/image_raw/compressed: sensor_msgs/CompressedImage png/jpeg
- /camera/depth/image_raw: sensor_msgs/Image 32FC1 (metres), when the frame has ``depth``
- /odom: nav_msgs/Odometry and /ground_truth/pose: geometry_msgs/PoseStamped,
  when the frame has a pose

Odometry carries ``record.extra['odom_pose']`` when a record has one (e.g. a
drifting estimate), else ``record.pose``, and ``extra['odom_pose_covariance']``
(6x6), ``extra['odom_twist']`` (6) and ``extra['odom_twist_covariance']`` (6x6)
when given (zeros, ROS's "unknown", otherwise); the ground-truth topic always carries
``record.pose``. Frames: odometry ``header.frame_id = odom_frame`` ('odom'),
ground truth ``world_frame`` ('world'); the odometry's ``child_frame_id`` is
``record.extra['body_frame']`` when given (the synthetic world's ``base_link``),
else the camera ``record.frame_id``.
- /tf_static: tf2_msgs/TFMessage of ``record.extra['tf_static']`` (the camera's
  mount), at the first frame carrying it and whenever it changes; recorded with a
  latched offered QoS, so ``play`` publishes it transient local as tf2's static
  broadcaster does

:func:`read_frames` re-assembles :class:`~bags_tools.records.FrameRecord`
objects from such topics (or a foreign bag's, see its parameters). Writing is
:class:`~bags_tools.bag_writer.BagWriter`'s, reading
:class:`~bags_tools.bag_reader.BagReader`'s.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator

import numpy as np

from airloop_core.frame_tree import tf_edges
from airloop_core.geometry import as_pose, interpolate_pose
from bags_tools import typestore as ts
from bags_tools.bag_reader import BagFormatError, BagReader, open_reader
from bags_tools.bag_writer import LATCHED_QOS, BagWriter
from bags_tools.progress import progress
from bags_tools.records import (
    TOPIC_CAMERA_INFO,
    TOPIC_DEPTH,
    TOPIC_ENVIRONMENT,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMAGE,
    TOPIC_IMAGE_COMPRESSED,
    TOPIC_ODOM,
    TOPIC_TF_STATIC,
    FrameRecord,
)

__all__ = ["DEFAULT_TOPICS", "pick_image_topic", "read_frames", "write_bag"]

# Keys of the ``topics=`` mapping of write_bag; a value of None switches that stream off.
DEFAULT_TOPICS = {
    "image": TOPIC_IMAGE,
    "compressed_image": TOPIC_IMAGE_COMPRESSED,
    "camera_info": TOPIC_CAMERA_INFO,
    "depth": TOPIC_DEPTH,
    "odom": TOPIC_ODOM,
    "ground_truth": TOPIC_GROUND_TRUTH,
    "environment": TOPIC_ENVIRONMENT,
    "tf_static": TOPIC_TF_STATIC,
}

def _resolve_topics(topics: dict | None) -> dict:
    unknown = set(topics or {}) - set(DEFAULT_TOPICS)
    if unknown:
        raise KeyError(f"unknown topic keys {sorted(unknown)}; valid: {sorted(DEFAULT_TOPICS)}")
    out = dict(DEFAULT_TOPICS)
    out.update(topics or {})
    return out


def _compression_format(compressed) -> str | None:
    if compressed is False or compressed is None:
        return None
    if compressed is True:
        return "png"
    c = str(compressed).lower()
    if c == "jpg":
        c = "jpeg"
    if c not in ("png", "jpeg"):
        raise ValueError(f"compressed must be False, True, 'png' or 'jpeg', got {compressed!r}")
    return c


def write_bag(
    records: Iterable[FrameRecord],
    out_dir,
    *,
    overwrite: bool = False,
    compressed: bool | str = False,
    topics: dict | None = None,
    total: int | None = None,
    quiet: bool | None = None,
    world_frame: str = "world",
    odom_frame: str = "odom",
    desc: str = "writing",
) -> dict[str, int]:
    """Write FrameRecords to a rosbag2/MCAP bag at ``out_dir``; returns messages per topic.

    ``compressed``: False -> sensor_msgs/Image; True/'png' -> lossless
    CompressedImage; 'jpeg' -> lossy CompressedImage (on ``topics['compressed_image']``).
    ``topics`` overrides names in :data:`DEFAULT_TOPICS` (None disables one).
    Records must have strictly increasing stamps and one image size; bad
    records raise ValueError naming the record index and nothing is left behind.
    """
    names = _resolve_topics(topics)
    fmt = _compression_format(compressed)
    image_topic = names["compressed_image"] if fmt else names["image"]
    if image_topic is None:
        raise ValueError("the image topic cannot be disabled")
    if total is None:
        total = getattr(records, "total", None)  # converters' RecordStream knows its length
    latched = {names[k]: LATCHED_QOS for k in ("environment", "tf_static") if names[k]}
    with BagWriter(out_dir, overwrite=overwrite, qos=latched) as bag:
        last_ns = -1
        env = None
        size = None
        tf_static = None  # the edges last written
        for n, rec in enumerate(progress(records, total=total, desc=desc, unit="frame", quiet=quiet)):
            what = f"record {n} (index {getattr(rec, 'index', '?')}, env {getattr(rec, 'env', '?')!r})"
            if not isinstance(rec, FrameRecord):
                raise TypeError(f"{what}: expected a FrameRecord, got {type(rec).__name__}")
            try:
                ns = ts.stamp_to_ns(rec.stamp)
            except ValueError as e:
                raise ValueError(f"{what}: {e}") from None
            if ns <= last_ns:
                raise ValueError(
                    f"{what}: stamp {rec.stamp!r} s is not after the previous frame's "
                    f"{last_ns / 1e9!r} s (stamps must strictly increase)"
                )
            last_ns = ns
            img = np.asarray(rec.image)
            if size is None:
                size = img.shape
            elif img.shape != size:
                raise ValueError(
                    f"{what}: image has shape {img.shape}, but earlier frames are {size} "
                    "(mixed image sizes in one bag)"
                )
            h, wd = img.shape[:2]
            fid = rec.frame_id
            if rec.env != env and names["environment"]:
                bag.write(names["environment"], ts.STRING, ns, ts.string_msg(rec.env))
            env = rec.env
            try:
                edges = (rec.extra or {}).get("tf_static")
                if edges and names["tf_static"]:
                    key = [(str(a), str(b), np.asarray(p, np.float64).tolist()) for a, b, p in edges]
                    if key != tf_static:
                        bag.write(names["tf_static"], ts.TF_MESSAGE, ns, ts.tf_message(edges, ns))
                        tf_static = key
                if rec.K is not None and names["camera_info"]:
                    bag.write(names["camera_info"], ts.CAMERA_INFO, ns, ts.camera_info_msg(rec.K, wd, h, ns, fid))
                if fmt:
                    bag.write(image_topic, ts.COMPRESSED_IMAGE, ns, ts.compressed_image_msg(img, ns, fid, fmt))
                else:
                    bag.write(image_topic, ts.IMAGE, ns, ts.image_msg(img, ns, fid))
                if rec.depth is not None and names["depth"]:
                    d = np.asarray(rec.depth)
                    if d.shape != (h, wd):
                        raise ValueError(f"depth has shape {d.shape}, image is {(h, wd)}")
                    bag.write(names["depth"], ts.IMAGE, ns, ts.depth_msg(d, ns, fid))
                if rec.pose is not None:
                    gt = as_pose(rec.pose, "pose")
                    odom = rec.extra.get("odom_pose") if rec.extra else None
                    odom = gt if odom is None else as_pose(odom, "extra['odom_pose']")
                    if names["odom"]:
                        ex = rec.extra or {}
                        bag.write(names["odom"], ts.ODOMETRY, ns, ts.odometry_msg(
                            odom, ns, odom_frame, ex.get("body_frame") or fid, pose_covariance=ex.get("odom_pose_covariance"),
                            twist=ex.get("odom_twist"), twist_covariance=ex.get("odom_twist_covariance")))
                    if names["ground_truth"]:
                        bag.write(names["ground_truth"], ts.POSE_STAMPED, ns, ts.pose_stamped_msg(gt, ns, world_frame))
            except ValueError as e:
                raise ValueError(f"{what}: {e}") from None
        if size is None:
            raise ValueError("no frames to write (the input produced no records)")
        return dict(bag.counts)


def pick_image_topic(reader: BagReader, image_topic: str | None, depth_topic: str | None) -> str:
    types = reader.topics()
    if image_topic is not None:
        if image_topic not in types:
            raise KeyError(f"image topic {image_topic} not in bag {reader.path} (topics: {sorted(types)})")
        if types[image_topic] not in (ts.IMAGE, ts.COMPRESSED_IMAGE):
            raise ValueError(f"topic {image_topic} has type {types[image_topic]}, not an image")
        return image_topic
    for t in (TOPIC_IMAGE, TOPIC_IMAGE_COMPRESSED):
        if t in types:
            return t
    cands = [t for t, m in types.items() if m in (ts.IMAGE, ts.COMPRESSED_IMAGE) and t != depth_topic]
    if len(cands) == 1:
        return cands[0]
    raise KeyError(
        f"cannot choose an image topic in {reader.path}: candidates {cands or 'none'}; "
        "pass image_topic="
    )


class _PoseTrack:
    """Stamped poses: exact look-up by stamp, optional interpolation in between."""

    def __init__(self, items: list[tuple[int, np.ndarray]]):
        items.sort(key=lambda x: x[0])
        self.by_ns = dict(items)
        self.ns = np.array([x[0] for x in items], dtype=np.int64)
        self.poses = np.array([x[1] for x in items]).reshape(-1, 7)

    def __bool__(self) -> bool:
        return bool(self.by_ns)

    def at(self, ns: int, interpolate: bool) -> np.ndarray | None:
        p = self.by_ns.get(ns)
        if p is not None or not interpolate or self.ns.size < 2:
            return None if p is None else p.copy()
        if ns < self.ns[0] or ns > self.ns[-1]:
            return None
        # Interpolate relative to the first stamp to keep float64 resolution at ns.
        rel = (self.ns - self.ns[0]) / 1e9
        return interpolate_pose((ns - self.ns[0]) / 1e9, rel, self.poses)


def read_frames(
    bag_dir,
    *,
    image_topic: str | None = None,
    odom_topic: str | None = TOPIC_ODOM,
    ground_truth_topic: str | None = TOPIC_GROUND_TRUTH,
    depth_topic: str | None = TOPIC_DEPTH,
    camera_info_topic: str | None = TOPIC_CAMERA_INFO,
    env_topic: str | None = TOPIC_ENVIRONMENT,
    tf_static_topic: str | None = TOPIC_TF_STATIC,
    pose_source: str = "auto",
    interpolate: bool = False,
    default_env: str | None = None,
    limit: int | None = None,
) -> Iterator[FrameRecord]:
    """Re-assemble FrameRecords (one per image message, in bag order) from a bag.

    - image: ``image_topic``, else /camera/image_raw, else the compressed topic,
      else the only Image/CompressedImage topic. rgb8/bgr8 -> (H, W, 3) RGB,
      mono8 -> (H, W) uint8 (kept as stored, not expanded).
    - stamp: the image header stamp (float seconds).
    - pose: ``pose_source`` 'ground_truth', 'odom' or 'auto' (ground truth when
      that topic exists, else odometry), matched by identical header stamp; with
      ``interpolate=True`` a pose between two samples is interpolated (linear
      position, slerp), never extrapolated. ``extra['odom_pose']`` holds the
      odometry pose when it differs from the chosen pose; the odometry message
      with the image's stamp gives ``extra['odom_pose_covariance']``,
      ``['odom_twist']`` and ``['odom_twist_covariance']`` when they are not all zero.
    - depth / K: message with the identical stamp (K: else the latest earlier one).
    - env: the last /airloop/environment string logged at or before the image
      message (bag log times), else
      ``default_env`` (default: the bag folder name).
    - index: ordinal of the frame within its environment segment (0, 1, ...).
    - ``extra['body_frame']``: the odometry's ``child_frame_id`` when it is not the
      image's frame; ``extra['tf_static']`` (on the first frame): the edges of every
      ``tf_static_topic`` message, as :func:`write_bag` takes them.
    """
    if pose_source not in ("auto", "ground_truth", "odom"):
        raise ValueError(f"pose_source must be 'auto', 'ground_truth' or 'odom', got {pose_source!r}")
    if limit is not None and limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    frames = _assemble(bag_dir, image_topic, odom_topic, ground_truth_topic, depth_topic,
                       camera_info_topic, env_topic, tf_static_topic, pose_source, interpolate, default_env)
    try:
        for k, rec in enumerate(frames):
            yield rec
            if limit is not None and k + 1 >= limit:
                return
    finally:
        frames.close()  # closes the bag even when the caller stops early


def _assemble(bag_dir, image_topic, odom_topic, ground_truth_topic, depth_topic,
              camera_info_topic, env_topic, tf_static_topic, pose_source, interpolate, default_env):
    with open_reader(bag_dir) as reader:
        types = reader.topics()
        img_topic = pick_image_topic(reader, image_topic, depth_topic)
        compressed = types[img_topic] == ts.COMPRESSED_IMAGE
        side = {t for t in (odom_topic, ground_truth_topic, camera_info_topic, env_topic, tf_static_topic)
                if t in types}
        gt_items, odom_items, infos, envs = [], [], [], []
        tf_static: list = []
        body_frames: dict[int, str] = {}  # stamp -> the odometry's child frame
        odom_extras: dict[int, dict] = {}  # stamp -> known covariance / twist of that odometry message
        # Pass 1: the small side streams, kept in memory.
        for conn, ns, raw in reader.messages(side):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == env_topic and conn.msgtype == ts.STRING:
                envs.append((ns, msg.data))
            elif conn.topic == ground_truth_topic and conn.msgtype == ts.POSE_STAMPED:
                gt_items.append((ts.time_ns(msg.header.stamp), ts.pose_from_msg(msg.pose)))
            elif conn.topic == odom_topic and conn.msgtype == ts.ODOMETRY:
                odom_items.append((ts.time_ns(msg.header.stamp), ts.pose_from_msg(msg.pose.pose)))
                extras = ts.odometry_extras_from_msg(msg)
                if extras:
                    odom_extras[ts.time_ns(msg.header.stamp)] = extras
                if msg.child_frame_id:
                    body_frames[ts.time_ns(msg.header.stamp)] = msg.child_frame_id
            elif conn.topic == tf_static_topic and conn.msgtype == ts.TF_MESSAGE:
                tf_static += tf_edges(msg)
            elif conn.topic == camera_info_topic and conn.msgtype == ts.CAMERA_INFO:
                infos.append((ts.time_ns(msg.header.stamp), ts.K_from_camera_info(msg)))
        gt, odom = _PoseTrack(gt_items), _PoseTrack(odom_items)
        if pose_source == "ground_truth" or (pose_source == "auto" and gt):
            primary, secondary = gt, odom
        else:
            primary, secondary = odom, None
        infos.sort(key=lambda x: x[0])
        info_ns = np.array([x[0] for x in infos], dtype=np.int64)
        env_ns = np.array([x[0] for x in envs], dtype=np.int64)
        fallback_env = default_env if default_env is not None else reader.path.name
        has_depth = depth_topic in types and types[depth_topic] == ts.IMAGE

        counters: dict[int, int] = {}

        def build(ns: int, img: np.ndarray, depth: np.ndarray | None) -> FrameRecord:
            # Environment by bag log time (header stamps of recorded bags may precede it).
            k = int(np.searchsorted(env_ns, log_times.pop(ns, ns), side="right")) - 1
            env = envs[k][1] if k >= 0 else fallback_env
            index = counters.get(k, 0)
            counters[k] = index + 1
            K = None
            if infos:
                j = int(np.searchsorted(info_ns, ns, side="right")) - 1
                if j >= 0:
                    K = infos[j][1].copy()
            pose = primary.at(ns, interpolate)
            extra = {}
            if secondary is not None:
                op = secondary.at(ns, interpolate)
                if op is not None and (pose is None or not np.array_equal(op, pose)):
                    extra["odom_pose"] = op
            if ns in odom_extras:
                extra.update({k: v.copy() for k, v in odom_extras[ns].items()})
            frame_id = frame_ids.pop(ns, "camera")
            if body_frames.get(ns, frame_id) != frame_id:
                extra["body_frame"] = body_frames[ns]
            if tf_static and first[0]:
                extra["tf_static"] = [(a, b, p.copy()) for a, b, p in tf_static]
            first[0] = False
            return FrameRecord(stamp=ts.ns_to_stamp(ns), env=env, image=img, index=index,
                               pose=pose, depth=depth, K=K, frame_id=frame_id, extra=extra)

        first = [True]  # the mount goes with the first frame only
        frame_ids: dict[int, str] = {}
        log_times: dict[int, int] = {}
        pending: deque[tuple[int, np.ndarray]] = deque()  # images waiting for their depth
        depths: dict[int, np.ndarray] = {}
        topics = [img_topic] + ([depth_topic] if has_depth else [])
        # Pass 2: images (and depth, paired by identical header stamp).
        for conn, log_ns, raw in reader.messages(topics):
            msg = reader.deserialize(raw, conn.msgtype)
            ns = ts.time_ns(msg.header.stamp)
            try:
                if conn.topic == img_topic:
                    img = ts.compressed_image_from_msg(msg) if compressed else ts.image_from_msg(msg)
                    frame_ids[ns] = msg.header.frame_id
                    log_times[ns] = log_ns
                    if not has_depth:
                        yield build(ns, img, None)
                    elif ns in depths:
                        # Images before this one found no depth: emit them first, in order.
                        while pending:
                            pns, pimg = pending.popleft()
                            yield build(pns, pimg, depths.pop(pns, None))
                        yield build(ns, img, depths.pop(ns))
                    else:
                        pending.append((ns, img))
                else:
                    d = ts.depth_from_msg(msg)
                    if any(p[0] == ns for p in pending):
                        while pending:
                            pns, pimg = pending.popleft()
                            yield build(pns, pimg, d if pns == ns else depths.pop(pns, None))
                            if pns == ns:
                                break
                    else:
                        depths[ns] = d
            except ValueError as e:
                raise BagFormatError(f"bad message on {conn.topic} in {reader.path}: {e}") from None
        while pending:
            pns, pimg = pending.popleft()
            yield build(pns, pimg, depths.pop(pns, None))
