"""Write and read the project's bags: rosbag2 folders, MCAP storage, ROS 2 Jazzy types.

Layout of a written bag (``write_bag``), per frame at the frame's stamp ``t``
(bag log time = message header stamp = ``t``):

- /airloop/environment: std_msgs/String (the env name), at the first frame of each env
- /camera/camera_info: sensor_msgs/CameraInfo, when the frame has ``K``
- /camera/image_raw: sensor_msgs/Image rgb8 ((H, W, 3)) or mono8 ((H, W)), or with
  ``compressed=`` /camera/image_raw/compressed: sensor_msgs/CompressedImage png/jpeg
- /camera/depth/image_raw: sensor_msgs/Image 32FC1 (metres), when the frame has ``depth``
- /odom: nav_msgs/Odometry and /ground_truth/pose: geometry_msgs/PoseStamped,
  when the frame has a pose

Odometry carries ``record.extra['odom_pose']`` when a record has one (e.g. a
drifting estimate), else ``record.pose``; the ground-truth topic always carries
``record.pose``. Frames: odometry ``header.frame_id = odom_frame`` ('odom'),
ground truth ``world_frame`` ('world'), both with the camera ``record.frame_id``
as the body (``child_frame_id``).

Bags are first written into a hidden temporary sibling folder and renamed into
place only after rosbags has closed the MCAP file and written metadata.yaml, so
an interrupted or failed conversion never leaves a complete-looking bag.

Reading: :func:`open_reader` (connections + raw message iterator, corrupt or
truncated files -> :class:`BagFormatError`) and :func:`read_frames`, which
re-assembles :class:`~bags_tools.records.FrameRecord` objects from the topics.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections import deque
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2 import Reader as _Rosbag2Reader

from airloop_core.geometry import interpolate_pose, quat_normalize
from bags_tools import typestore as ts
from bags_tools.progress import progress
from bags_tools.records import (
    TOPIC_CAMERA_INFO,
    TOPIC_DEPTH,
    TOPIC_ENVIRONMENT,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMAGE,
    TOPIC_IMAGE_COMPRESSED,
    TOPIC_ODOM,
    FrameRecord,
)

__all__ = [
    "BagFormatError",
    "BagReader",
    "BagWriter",
    "DEFAULT_TOPICS",
    "check_output",
    "is_bag_dir",
    "open_reader",
    "read_frames",
    "write_bag",
]

# Keys of the ``topics=`` mapping of write_bag; a value of None switches that stream off.
DEFAULT_TOPICS = {
    "image": TOPIC_IMAGE,
    "compressed_image": TOPIC_IMAGE_COMPRESSED,
    "camera_info": TOPIC_CAMERA_INFO,
    "depth": TOPIC_DEPTH,
    "odom": TOPIC_ODOM,
    "ground_truth": TOPIC_GROUND_TRUTH,
    "environment": TOPIC_ENVIRONMENT,
}

# Quaternions further than this from unit norm are renormalised before writing;
# closer ones are written bit-for-bit so poses round-trip exactly.
_UNIT_TOL = 1e-9


class BagFormatError(ValueError):
    """A bag that cannot be read: missing metadata, truncated or corrupt storage."""


# --------------------------------------------------------------------- writing


def is_bag_dir(path) -> bool:
    """True when ``path`` is a rosbag2 folder (has a metadata.yaml)."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


def check_output(out_dir, overwrite: bool = False) -> Path:
    """Validate an output bag folder before any work is done.

    Existing output is refused unless ``overwrite``; even then only an empty
    folder or a rosbag2 folder is replaced (never an arbitrary directory/file).
    """
    out = Path(out_dir)
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise FileExistsError(f"output already exists: {out} (pass --overwrite to replace it)")
        if not out.is_dir() or not (is_bag_dir(out) or not any(out.iterdir())):
            raise FileExistsError(
                f"refusing to overwrite {out}: it is not a rosbag2 folder (no metadata.yaml)"
            )
    return out


class BagWriter:
    """Context manager writing one rosbag2/MCAP bag atomically.

    ``with BagWriter(out) as w: w.write(topic, msgtype, ns, msg)``. On a clean
    exit the bag is closed and renamed to ``out``; on any exception (including
    KeyboardInterrupt) the temporary folder is deleted and ``out`` is untouched.
    """

    def __init__(self, out_dir, *, overwrite: bool = False):
        self.out_dir = check_output(out_dir, overwrite)
        self.overwrite = overwrite
        self.counts: dict[str, int] = {}
        self._conns: dict[str, object] = {}
        self._tmp_root: Path | None = None
        self._writer: Writer | None = None

    def __enter__(self) -> BagWriter:
        parent = self.out_dir.parent
        parent.mkdir(parents=True, exist_ok=True)
        # The bag folder inside the temp root already has its final name, because
        # rosbags names the .mcap file (and metadata's file list) after it.
        self._tmp_root = Path(tempfile.mkdtemp(prefix=f".{self.out_dir.name}.partial-", dir=parent))
        self._writer = Writer(
            self._tmp_root / self.out_dir.name, version=9, storage_plugin=StoragePlugin.MCAP
        )
        self._writer.open()
        return self

    def connection(self, topic: str, msgtype: str):
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=ts.jazzy())
            self._conns[topic] = conn
            self.counts[topic] = 0
        elif conn.msgtype != msgtype:
            raise ValueError(f"topic {topic} already carries {conn.msgtype}, cannot write {msgtype}")
        return conn

    def write(self, topic: str, msgtype: str, ns: int, msg) -> None:
        """Serialise ``msg`` (a Jazzy typestore object) to CDR and write it at log time ``ns``."""
        self.connection(topic, msgtype)  # type clash -> ValueError before serialising
        self.write_cdr(topic, msgtype, ns, ts.jazzy().serialize_cdr(msg, msgtype))

    def write_cdr(self, topic: str, msgtype: str, ns: int, data) -> None:
        """Write already serialised CDR bytes of a Jazzy ``msgtype``."""
        conn = self.connection(topic, msgtype)
        self._writer.write(conn, int(ns), data)
        self.counts[topic] += 1

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._writer.close()
                self._writer = None
                self._install()
            else:
                self._writer.abort()
                self._writer = None
        finally:
            if self._tmp_root is not None and self._tmp_root.exists():
                shutil.rmtree(self._tmp_root, ignore_errors=True)
        return False

    def _install(self) -> None:
        new = self._tmp_root / self.out_dir.name
        if self.out_dir.exists():
            # Re-check: something may have appeared while we were writing.
            check_output(self.out_dir, self.overwrite)
            old = self._tmp_root / ".replaced"
            os.rename(self.out_dir, old)
            try:
                os.rename(new, self.out_dir)
            except BaseException:
                os.rename(old, self.out_dir)
                raise
        else:
            os.rename(new, self.out_dir)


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


def _checked_pose(pose, what: str) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (7,):
        raise ValueError(f"{what} must have shape (7,) as [x,y,z,qx,qy,qz,qw], got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what} contains NaN/inf: {p.tolist()}")
    n = float(np.linalg.norm(p[3:]))
    if abs(n - 1.0) > _UNIT_TOL:
        p = p.copy()
        p[3:] = quat_normalize(p[3:])  # raises on a zero quaternion
    return p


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
    with BagWriter(out_dir, overwrite=overwrite) as bag:
        last_ns = -1
        env = None
        size = None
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
                    gt = _checked_pose(rec.pose, "pose")
                    odom = rec.extra.get("odom_pose") if rec.extra else None
                    odom = gt if odom is None else _checked_pose(odom, "extra['odom_pose']")
                    if names["odom"]:
                        bag.write(names["odom"], ts.ODOMETRY, ns, ts.odometry_msg(odom, ns, odom_frame, fid))
                    if names["ground_truth"]:
                        bag.write(names["ground_truth"], ts.POSE_STAMPED, ns, ts.pose_stamped_msg(gt, ns, world_frame))
            except ValueError as e:
                raise ValueError(f"{what}: {e}") from None
        if size is None:
            raise ValueError("no frames to write (the input produced no records)")
        return dict(bag.counts)


# --------------------------------------------------------------------- reading

# A damaged MCAP / metadata surfaces as almost any exception inside the parser
# (ReaderError, struct.error, OverflowError, IndexError, ...): all mean "corrupt".
_CORRUPT = (Exception,)


class BagReader:
    """An open rosbag2 bag. Use as ``with open_reader(p) as (connections, messages):``.

    Attributes: ``path``, ``connections`` (rosbags Connection list, each with
    ``topic``, ``msgtype``, ``msgcount``), ``start_ns``/``end_ns``/``message_count``
    from metadata. ``messages(topics)`` yields ``(connection, log_time_ns, raw_cdr)``
    in log-time order; ``deserialize(raw, msgtype)`` decodes CDR with Jazzy types.
    """

    def __init__(self, bag_dir):
        self.path = Path(bag_dir)
        p = self.path
        if not p.exists():
            raise FileNotFoundError(f"bag not found: {p}")
        if p.is_file() and p.suffix == ".bag":
            raise BagFormatError(
                f"{p} is a ROS 1 bag; convert it first: airloop-bags convert ros1 {p} OUT"
            )
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            # A folder with a single .mcap but no metadata.yaml: the MCAP file carries
            # its own rosbag2 metadata, so read that file directly.
            mcaps = sorted(p.glob("*.mcap"))
            if len(mcaps) != 1:
                raise BagFormatError(f"not a rosbag2 folder: {p} has no metadata.yaml")
            p = mcaps[0]
        try:
            self._reader = None
            self._reader = _Rosbag2Reader(p)
            self._reader.open()
        except FileNotFoundError as e:
            raise BagFormatError(f"cannot open bag {p}: {e}") from None
        except _CORRUPT as e:
            raise BagFormatError(f"corrupt or truncated bag {p}: {_one_line(e)}") from None
        self.connections = list(self._reader.connections)
        self.start_ns = int(self._reader.start_time) if self._reader.message_count else 0
        self.end_ns = int(self._reader.end_time) if self._reader.message_count else 0
        self.message_count = int(self._reader.message_count)

    def topics(self) -> dict[str, str]:
        """topic -> message type."""
        return {c.topic: c.msgtype for c in self.connections}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[object, int, bytes]]:
        conns = self.connections
        if topics is not None:
            wanted = set(topics)
            conns = [c for c in conns if c.topic in wanted]
            if not conns:
                return
        try:
            yield from self._reader.messages(connections=conns)
        except _CORRUPT as e:
            raise BagFormatError(f"corrupt or truncated bag {self.path}: {_one_line(e)}") from None

    def deserialize(self, raw, msgtype: str):
        try:
            return ts.jazzy().deserialize_cdr(raw, msgtype)
        except Exception as e:  # noqa: BLE001 - any decoder failure means a damaged message
            raise BagFormatError(
                f"corrupt message of type {msgtype} in bag {self.path}: {_one_line(e)}"
            ) from None

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def __iter__(self):
        # Lets callers unpack ``connections, messages = open_reader(p)``.
        yield self.connections
        yield self.messages()


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:300]


def open_reader(bag_dir) -> BagReader:
    """Open a rosbag2 folder (or its .mcap file); BagFormatError / FileNotFoundError on failure.

    The result is a context manager and unpacks to ``(connections, messages)``.
    """
    return BagReader(bag_dir)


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
      odometry pose when it differs from the chosen pose.
    - depth / K: message with the identical stamp (K: else the latest earlier one).
    - env: the last /airloop/environment string logged at or before the image
      message (bag log times), else
      ``default_env`` (default: the bag folder name).
    - index: ordinal of the frame within its environment segment (0, 1, ...).
    """
    if pose_source not in ("auto", "ground_truth", "odom"):
        raise ValueError(f"pose_source must be 'auto', 'ground_truth' or 'odom', got {pose_source!r}")
    if limit is not None and limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    frames = _assemble(bag_dir, image_topic, odom_topic, ground_truth_topic, depth_topic,
                       camera_info_topic, env_topic, pose_source, interpolate, default_env)
    try:
        for k, rec in enumerate(frames):
            yield rec
            if limit is not None and k + 1 >= limit:
                return
    finally:
        frames.close()  # closes the bag even when the caller stops early


def _assemble(bag_dir, image_topic, odom_topic, ground_truth_topic, depth_topic,
              camera_info_topic, env_topic, pose_source, interpolate, default_env):
    with open_reader(bag_dir) as reader:
        types = reader.topics()
        img_topic = pick_image_topic(reader, image_topic, depth_topic)
        compressed = types[img_topic] == ts.COMPRESSED_IMAGE
        side = {t for t in (odom_topic, ground_truth_topic, camera_info_topic, env_topic) if t in types}
        gt_items, odom_items, infos, envs = [], [], [], []
        # Pass 1: the small side streams, kept in memory.
        for conn, ns, raw in reader.messages(side):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == env_topic and conn.msgtype == ts.STRING:
                envs.append((ns, msg.data))
            elif conn.topic == ground_truth_topic and conn.msgtype == ts.POSE_STAMPED:
                gt_items.append((ts.time_ns(msg.header.stamp), ts.pose_from_msg(msg.pose)))
            elif conn.topic == odom_topic and conn.msgtype == ts.ODOMETRY:
                odom_items.append((ts.time_ns(msg.header.stamp), ts.pose_from_msg(msg.pose.pose)))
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
            return FrameRecord(stamp=ts.ns_to_stamp(ns), env=env, image=img, index=index,
                               pose=pose, depth=depth, K=K, frame_id=frame_ids.pop(ns, "camera"),
                               extra=extra)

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
