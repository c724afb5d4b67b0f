"""A fleet of nodes sharing keyframes over DDS: this robot's keyframes out, the others' kept and queried.

Each node (``fleet.enabled``) publishes its keyframes on one topic shared by all
robots (``fleet.topic``, ``airloop_msgs/SharedKeyframe``): descriptor as half
floats, and what verification needs (keypoints, local descriptors, depths at
the keypoints, the camera's K). It keeps the other robots' keyframes in a
bounded store per robot (:class:`FleetStore`: ``fleet.max_keyframes_per_robot``
each, oldest out first; ``fleet.max_robots`` robots) and the worker queries each
new own keyframe against them as well as against its own database; the
verification thread checks the best ``fleet.top_k`` like any other match
(RGB-D PnP on the other robot's depths) and the verified ones become
inter-robot candidates (``match_robot`` set).

Received keyframes are refused, each with a counted reason (:class:`FleetRejected`,
the drop counter's key; ``dropped.fleet_*`` in the diagnostics) when the robot
id is empty or over :data:`MAX_ROBOT_ID_BYTES`, the model family or the
descriptor dimension differ from this node's, the descriptor is NaN/inf, zero
or of the wrong length, the keyframe was seen already (duplicate) or is older
than the robot's newest (replayed), or its features or intrinsics are
malformed. A keyframe carrying this node's own robot id and session is its own
(DDS delivers a node's publications to itself): ignored, counted as
``fleet_own_ignored``; the same id from another session is a second robot
configured with this robot's id (``fleet_robot_id_conflict``).

Sessions: every node start draws a random ``session``. A known robot with a new
session restarted (its ids begin again): its older keyframes are dropped
(``fleet_robot_restarts``) and the new ones stored; a keyframe of a session the
robot already left is a replay.

Descriptors are comparable across robots only when their models are: the
model family is the architecture, input size, dimension and a hash of the
initial weights (``model.weights``, ``training.seed``; before a state is
loaded), or ``fleet.model_family`` when set. With training on
each robot's model moves away from that start; candidates carry this node's
query ``model_version``, the store keeps each keyframe's sender version.

Outgoing keyframes (:meth:`FleetStore.own_keyframe` from the worker, then
:meth:`FleetStore.own_features` from the verification thread once the
features exist) go to ``on_share(SharedKeyframe)``; the node encodes
(:func:`encode`) and publishes. Without verification a keyframe is shared at
once with its descriptor only.

State: the per-robot stores and the outgoing keyframes waiting for their
features, under ``_lock`` (the subscription callback adds, the worker queries,
the verification thread completes shares). No rclpy here: :func:`encode` and
:func:`decode` take message objects by their fields.
"""

from __future__ import annotations

import array
import dataclasses
import hashlib
import os
import secrets
import threading
from collections import OrderedDict, deque
from typing import Callable

import numpy as np

from airloop_core.index import Match
from airloop_core.rejection import ReasonError
from airloop_core.verification import LocalFeatures, check_intrinsics

from .database import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES, check_name, text_too_long
from .stats import Stats

__all__ = ["FleetRejected", "FleetStore", "SharedKeyframe", "MAX_ROBOT_ID_BYTES", "decode", "encode",
           "model_family", "robot_id_from_namespace"]

MAX_ROBOT_ID_BYTES = 64
MAX_MODEL_FAMILY_BYTES = 256
MAX_SHARED_FEATURES = 20000  # a keyframe with more keypoints is refused (ORB default 500)
MAX_IMAGE_SIDE = 16384
# local descriptor bytes per feature on the wire: orb raw, sift as half floats
_HALF = np.dtype("<f2")
_MAX_HALF_DEPTH_M = 60000.0
_WIRE = {"orb": (32, np.dtype(np.uint8)), "sift": (128, _HALF)}
_RETIRED_SESSIONS = 8  # sessions remembered per robot, to tell a replay from a restart
_PENDING_MARGIN = 8  # outgoing keyframes waiting for features: the verification queue plus this
# Python objects around a stored keyframe's arrays (dataclass, LocalFeatures, numpy headers, the row)
_KEYFRAME_OVERHEAD = 2048


class FleetRejected(ReasonError):
    """A shared keyframe refused by the fleet store (its ``reason`` is the drop counter's key)."""

    REASONS = {
        "fleet_robot_id_empty": "robot_id is empty or blank",
        "fleet_robot_id_too_long": f"robot_id is longer than {MAX_ROBOT_ID_BYTES} bytes (UTF-8)",
        "fleet_robot_id_conflict": "another node publishes with this node's robot_id (another session)",
        "fleet_too_many_robots": "more robots than fleet.max_robots",
        "fleet_model_family_mismatch": "model_family differs from this node's (descriptors not comparable)",
        "fleet_descriptor_dim_mismatch": "descriptor_dim differs from this node's model.dim",
        "fleet_descriptor_malformed": "descriptor_fp16 is not descriptor_dim half floats",
        "fleet_descriptor_not_finite": "the descriptor holds NaN or inf",
        "fleet_descriptor_zero": "the descriptor is a zero vector",
        "fleet_stamp_not_positive": "header stamp zero or negative",
        "fleet_environment_invalid": f"environment empty or longer than {MAX_ENVIRONMENT_BYTES} bytes",
        "fleet_frame_id_too_long": f"header.frame_id longer than {MAX_FRAME_ID_BYTES} bytes",
        "fleet_duplicate": "a keyframe of this robot and session already stored",
        "fleet_replayed": "older than the robot's newest keyframe, or from a session it already left",
        "fleet_features_malformed": "feature arrays of inconsistent lengths, unknown kind or bad values",
        "fleet_camera_invalid": "intrinsics k unusable for the image size",
        "fleet_signature_invalid": "the signature does not verify with the fleet key (fleet.key_file): refused "
                                   "before anything else of the message is read",
        "fleet_robot_not_allowed": "robot_id is not in fleet.allowed_robots",
        "fleet_stamp_ahead": "stamp further ahead of this node's clock than fleet.max_stamp_ahead_s",
        "fleet_too_large": "one keyframe is larger than fleet.max_bytes_per_robot",
    }


def robot_id_from_namespace(namespace: str) -> str:
    """``/robot1`` -> ``robot1``, ``/fleet/a`` -> ``fleet/a``, ``/`` -> ``''``."""
    return str(namespace).strip("/")


def check_robot_id(robot_id) -> str:
    """``robot_id`` when usable as a fleet id; FleetRejected naming the limit otherwise."""
    return check_name(robot_id, "robot_id", MAX_ROBOT_ID_BYTES, FleetRejected, "fleet_robot_id_empty",
                      "fleet_robot_id_too_long")


def model_family(model, backbone: str, dim: int, input_hw: tuple[int, int]) -> str:
    """``<backbone>-d<dim>-<h>x<w>-<sha256 of the weights, 16 hex>``: equal only for interchangeable models."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return f"{backbone}-d{int(dim)}-{int(input_hw[0])}x{int(input_hw[1])}-{h.hexdigest()[:16]}"


@dataclasses.dataclass(frozen=True)
class SharedKeyframe:
    """One robot's keyframe as the fleet shares it (decoded and checked, or about to be encoded).

    Stands in for a :class:`~airloop_ros.database.KeyframeRecord` in a
    :class:`~airloop_ros.records.Matches` pair (``id``, ``stamp_ns``, ``pose``
    None: its pose is in the other robot's odometry frame).
    """

    robot_id: str
    session: int
    keyframe_id: int
    stamp_ns: int
    frame_id: str
    environment: str
    model_family: str
    model_version: int
    descriptor: np.ndarray  # float32 (dim,), unit length
    features: LocalFeatures | None = None
    K: np.ndarray | None = None  # 3x3 at features.image_size
    sequence: int = 0  # the sender's message count in its session (set when shared)

    @property
    def id(self) -> int:
        return self.keyframe_id

    @property
    def nbytes(self) -> int:
        """What storing it costs: its arrays plus a fixed allowance for the objects around them."""
        n = _KEYFRAME_OVERHEAD + self.descriptor.nbytes + len(self.frame_id) + len(self.environment)
        f = self.features
        if f is not None:
            n += sum(a.nbytes for a in (f.keypoints, f.descriptors, f.depth, f.colours, f.white) if a is not None)
        return n

    @property
    def pose(self):
        return None


# ---------------------------------------------------------------- wire format
def _half(a: np.ndarray) -> bytes:
    return np.asarray(a, np.float32).astype(_HALF).tobytes()


def encode(kf: SharedKeyframe, msg):
    """Fill ``msg`` (an airloop_msgs/SharedKeyframe) from ``kf``; returns it."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(kf.stamp_ns // 10**9), int(kf.stamp_ns % 10**9)
    msg.header.frame_id = kf.frame_id
    msg.robot_id = kf.robot_id
    msg.session = int(kf.session)
    msg.sequence = int(kf.sequence)
    msg.keyframe_id = int(kf.keyframe_id)
    msg.environment = kf.environment
    msg.model_family = kf.model_family
    msg.descriptor_dim = int(kf.descriptor.shape[0])
    msg.model_version = int(kf.model_version)
    msg.descriptor_fp16 = _half(kf.descriptor)
    f = kf.features
    if f is not None and kf.K is not None:
        msg.feature_kind = f.kind
        msg.image_height, msg.image_width = (int(v) for v in f.image_size)
        msg.k = [float(v) for v in np.asarray(kf.K, np.float64).reshape(9)]
        msg.keypoints = _floats(f.keypoints)
        msg.local_descriptors = np.ascontiguousarray(f.descriptors).astype(_WIRE[f.kind][1]).tobytes()
        msg.depth_fp16 = _half(_depth_for_half(f.depth)) if f.depth is not None else b""
        msg.colours = np.ascontiguousarray(f.colours, np.uint8).tobytes() if f.colours is not None else b""
        msg.white = _floats(f.white if f.white is not None else np.zeros(0, np.float32))
    return msg


def _depth_for_half(z: np.ndarray) -> np.ndarray:
    """Depths a half float holds: beyond its range (65504) or not positive is unknown (NaN), as in LocalFeatures."""
    z = np.asarray(z, np.float32)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(z) & (z > 0) & (z < _MAX_HALF_DEPTH_M), z, np.float32(np.nan))


def _floats(a) -> array.array:
    """A float32[] field's value (rclpy takes array.array('f'), not numpy)."""
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(a, np.float32).reshape(-1).tobytes())
    return out


def _bytes(v) -> bytes:
    return v if isinstance(v, bytes) else bytes(v)


def _decode_features(msg) -> tuple[LocalFeatures | None, np.ndarray | None]:
    kind = msg.feature_kind
    if kind == "":
        return None, None

    def bad(why):
        return FleetRejected("fleet_features_malformed", why)

    if kind not in _WIRE:
        raise bad(f"feature_kind {kind[:32]!r} is not one of {sorted(_WIRE)}")
    h, w = int(msg.image_height), int(msg.image_width)
    if not (0 < h <= MAX_IMAGE_SIDE and 0 < w <= MAX_IMAGE_SIDE):
        raise bad(f"image size {w}x{h}")
    K = np.asarray(msg.k, np.float64)
    why = check_intrinsics(K.reshape(3, 3), (h, w)) if K.size == 9 else f"k has {K.size} values, not 9"
    K = K.reshape(3, 3) if K.size == 9 else K
    if why is not None:
        raise FleetRejected("fleet_camera_invalid", why)
    kp = np.asarray(msg.keypoints, np.float32)
    if kp.size % 2 or kp.size // 2 > MAX_SHARED_FEATURES:
        raise bad(f"{kp.size} keypoint values (2 per feature, at most {MAX_SHARED_FEATURES} features)")
    n = kp.size // 2
    kp = kp.reshape(n, 2)
    if not np.isfinite(kp).all() or n and (kp.min() < -1.0 or kp[:, 0].max() > w or kp[:, 1].max() > h):
        raise bad(f"keypoints outside the {w}x{h} image or not finite")
    width, wire = _WIRE[kind]
    raw = _bytes(msg.local_descriptors)
    if len(raw) != n * width * np.dtype(wire).itemsize:
        raise bad(f"local_descriptors has {len(raw)} bytes, {n} {kind} features need "
                  f"{n * width * np.dtype(wire).itemsize}")
    desc = np.frombuffer(raw, wire).reshape(n, width).copy()
    if wire == _HALF:
        desc = desc.astype(np.float32)
    if desc.dtype.kind == "f" and not np.isfinite(desc).all():
        raise bad("sift descriptors hold NaN or inf")
    depth = None
    zraw = _bytes(msg.depth_fp16)
    if zraw:
        if len(zraw) != 2 * n:
            raise bad(f"depth_fp16 has {len(zraw)} bytes, {n} features need {2 * n}")
        depth = np.frombuffer(zraw, _HALF).astype(np.float32)
        with np.errstate(invalid="ignore"):
            if np.isinf(depth).any() or (depth < 0).any():
                raise bad("depth holds inf or negative values (NaN is unknown)")
    colours = white = None
    craw, wv = _bytes(msg.colours), np.asarray(msg.white, np.float32)
    if craw or wv.size:
        if len(craw) != 3 * n or wv.size != 3:
            raise bad(f"colours has {len(craw)} bytes (3 per feature) and white {wv.size} values (3)")
        colours = np.frombuffer(craw, np.uint8).reshape(n, 3).copy()
        white = wv.copy()
    try:
        return LocalFeatures(kind, kp.copy(), desc, (h, w), depth, colours, white), K
    except ValueError as exc:
        raise bad(str(exc)) from None


def decode(msg) -> SharedKeyframe:
    """A received airloop_msgs/SharedKeyframe -> :class:`SharedKeyframe`; FleetRejected when malformed.

    Checks the message alone (ids, strings, descriptor, features); what depends
    on the receiver (family, dimension, duplicates) is :meth:`FleetStore.add`'s.
    """
    robot = check_robot_id(msg.robot_id)
    stamp_ns = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
    if stamp_ns <= 0:
        raise FleetRejected("fleet_stamp_not_positive", f"stamp {stamp_ns} ns")
    env = msg.environment
    if not env.strip() or text_too_long(env, MAX_ENVIRONMENT_BYTES) is not None:
        raise FleetRejected("fleet_environment_invalid", f"environment of {len(env)} characters")
    if text_too_long(msg.header.frame_id, MAX_FRAME_ID_BYTES) is not None:
        raise FleetRejected("fleet_frame_id_too_long", f"frame_id of {len(msg.header.frame_id)} characters")
    family = msg.model_family
    if text_too_long(family, MAX_MODEL_FAMILY_BYTES) is not None:
        raise FleetRejected("fleet_model_family_mismatch", f"model_family of {len(family)} characters")
    dim = int(msg.descriptor_dim)
    raw = _bytes(msg.descriptor_fp16)
    if dim <= 0 or len(raw) != 2 * dim:
        raise FleetRejected("fleet_descriptor_malformed", f"{len(raw)} bytes for descriptor_dim {dim}")
    d = np.frombuffer(raw, _HALF).astype(np.float32)
    if not np.isfinite(d).all():
        raise FleetRejected("fleet_descriptor_not_finite", f"descriptor of keyframe {int(msg.keyframe_id)}")
    norm = float(np.linalg.norm(d.astype(np.float64)))
    if norm == 0.0:
        raise FleetRejected("fleet_descriptor_zero", f"descriptor of keyframe {int(msg.keyframe_id)}")
    features, K = _decode_features(msg)
    return SharedKeyframe(robot, int(msg.session), int(msg.keyframe_id), stamp_ns, msg.header.frame_id, env,
                          family, int(msg.model_version), (d / norm).astype(np.float32), features, K,
                          int(msg.sequence))


# ---------------------------------------------------------------- the store
class _Robot:
    """One other robot's keyframes: rows of a descriptor matrix (freed rows reused), oldest out first,
    with the bytes they hold and the newest keyframe id and message sequence of its session."""

    def __init__(self, session: int, dim: int, capacity: int):
        self.session = session
        self.retired: deque[int] = deque(maxlen=_RETIRED_SESSIONS)
        self.capacity = capacity
        self.desc = np.zeros((min(capacity, 64), dim), np.float32)
        self._clear()

    def _clear(self) -> None:
        self.rows: list[SharedKeyframe | None] = []
        self.free: list[int] = []
        self.order: deque[tuple[int, int]] = deque()  # (arrival, row), oldest first
        self.slot: dict[int, int] = {}  # keyframe id -> row
        self.newest = -1
        self.sequence = -1
        self.bytes = 0

    def restart(self, session: int) -> int:
        self.retired.append(self.session)
        self.session = session
        n = len(self.slot)
        self._clear()
        return n

    def __len__(self) -> int:
        return len(self.slot)

    def oldest_arrival(self) -> int | None:
        return self.order[0][0] if self.order else None

    def evict_oldest(self) -> None:
        _, row = self.order.popleft()
        kf = self.rows[row]
        del self.slot[kf.keyframe_id]
        self.rows[row] = None
        self.desc[row] = 0.0
        self.free.append(row)
        self.bytes -= kf.nbytes

    def add(self, kf: SharedKeyframe, arrival: int) -> int:
        """Store ``kf``; how many keyframes left to make room (``capacity``)."""
        evicted = 0
        while len(self.slot) >= self.capacity:
            self.evict_oldest()
            evicted += 1
        if self.free:
            row = self.free.pop()
            self.rows[row] = kf
        else:
            row = len(self.rows)
            if row == len(self.desc):
                grown = np.zeros((min(self.capacity, 2 * row), self.desc.shape[1]), np.float32)
                grown[:row] = self.desc
                self.desc = grown
            self.rows.append(kf)
        self.desc[row] = kf.descriptor
        self.slot[kf.keyframe_id] = row
        self.order.append((arrival, row))
        self.newest = kf.keyframe_id
        self.sequence = max(self.sequence, kf.sequence)
        self.bytes += kf.nbytes
        return evicted


class FleetStore:
    """See the module docstring. ``drop(reason, detail)`` counts refusals (the admission's)."""

    def __init__(self, robot_id: str, dim: int, family: str, *, within_environment: bool = True, top_k: int = 3,
                 min_similarity: float = -1.0, max_per_robot: int = 2000, max_robots: int = 16,
                 share_features: bool = True, await_features: bool = True, pending_size: int = 32,
                 stats: Stats | None = None, drop: Callable[[str, str], None] | None = None,
                 session: int | None = None, key: bytes | None = None, allowed_robots: tuple[str, ...] = (),
                 max_bytes_per_robot: int = 64 << 20, max_bytes: int = 256 << 20,
                 max_stamp_ahead_s: float = 60.0):
        try:
            self.robot_id = check_robot_id(robot_id)
        except FleetRejected as exc:
            raise ValueError(f"fleet.robot_id: {exc.detail} (the root namespace gives none: set fleet.robot_id "
                             "or run under a namespace)") from None
        if text_too_long(family, MAX_MODEL_FAMILY_BYTES) is not None or not family:
            raise ValueError(f"fleet.model_family must be 1..{MAX_MODEL_FAMILY_BYTES} bytes, got {len(family)} "
                             "characters")
        self.dim = int(dim)
        self.family = family
        self.within_environment = bool(within_environment)
        self.top_k = int(top_k)
        self.min_similarity = float(min_similarity)
        self.max_per_robot = int(max_per_robot)
        self.max_robots = int(max_robots)
        self.share_features = bool(share_features)
        self.await_features = bool(await_features)
        self.session = int(secrets.randbits(63) if session is None else session)
        self.stats = stats or Stats()
        self.drop = drop or (lambda reason, detail: self.stats.drop(reason))
        self.on_share: Callable[[SharedKeyframe], None] = lambda kf: None
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self._pending: OrderedDict[int, SharedKeyframe] = OrderedDict()
        self._pending_size = int(pending_size) + _PENDING_MARGIN
        self.key = key or None
        self.allowed = frozenset(allowed_robots)
        if self.allowed and self.robot_id in self.allowed and len(self.allowed) == 1:
            raise ValueError("fleet.allowed_robots names only this robot: no other robot could be heard")
        if not 0 < max_bytes_per_robot <= max_bytes:
            raise ValueError(f"fleet.max_bytes_per_robot ({max_bytes_per_robot}) must be > 0 and <= fleet.max_bytes "
                             f"({max_bytes})")
        self.max_bytes_per_robot = int(max_bytes_per_robot)
        self.max_bytes = int(max_bytes)
        self.max_stamp_ahead_ns = int(max_stamp_ahead_s * 1e9)
        self._arrivals = 0
        self._sequence = 0  # of this node's own shared messages (this session)

    @classmethod
    def from_params(cls, p: dict, model, stats: Stats, drop) -> "FleetStore":
        family = p["fleet.model_family"] or model_family(model, p["model.backbone"], p["model.dim"],
                                                         (p["model.input_height"], p["model.input_width"]))
        from .fleet_auth import read_key

        key = read_key(os.path.expanduser(p["fleet.key_file"])) if p["fleet.key_file"] else None
        allowed = tuple(r.strip() for r in p["fleet.allowed_robots"].split(",") if r.strip())
        for r in allowed:
            try:
                check_robot_id(r)
            except FleetRejected as exc:
                raise ValueError(f"fleet.allowed_robots: {exc.detail}") from None
        return cls(p["fleet.robot_id"], p["model.dim"], family, within_environment=p["retrieval.within_environment"],
                   top_k=p["fleet.top_k"], min_similarity=p["retrieval.min_similarity"],
                   max_per_robot=p["fleet.max_keyframes_per_robot"], max_robots=p["fleet.max_robots"],
                   share_features=p["fleet.share_features"], await_features=p["verification.enabled"],
                   pending_size=p["verification.queue_size"], stats=stats, drop=drop, key=key,
                   allowed_robots=allowed, max_bytes_per_robot=int(p["fleet.max_mib_per_robot"] * 2**20),
                   max_bytes=int(p["fleet.max_mib"] * 2**20), max_stamp_ahead_s=p["fleet.max_stamp_ahead_s"])

    @property
    def authenticated(self) -> bool:
        return self.key is not None

    # ---------------------------------------------------------------- incoming (subscription callback)
    def receive(self, msg, now_ns: int = 0) -> bool:
        """Check, decode and store one received message; False when refused (counted) or our own.
        ``now_ns``: this node's clock (0: unknown, e.g. sim time before /clock), for the stamp check."""
        self.stats.count("fleet_received")
        if msg.robot_id == self.robot_id and int(msg.session) == self.session:  # our own, echoed: not decoded
            self.stats.count("fleet_own_ignored")
            return False
        try:
            if self.key is not None:
                from .fleet_auth import verify

                if not verify(self.key, msg):  # before anything of it is read, let alone stored
                    raise FleetRejected("fleet_signature_invalid", f"claimed robot_id {str(msg.robot_id)[:64]!r}")
            kf = decode(msg)
            if self.allowed and kf.robot_id not in self.allowed:
                raise FleetRejected("fleet_robot_not_allowed", f"{kf.robot_id!r}")
            if now_ns > 0 and kf.stamp_ns > now_ns + self.max_stamp_ahead_ns:
                raise FleetRejected("fleet_stamp_ahead", f"{kf.robot_id}: keyframe {kf.keyframe_id} stamped "
                                    f"{(kf.stamp_ns - now_ns) * 1e-9:.1f} s ahead of this node's clock")
            return self.add(kf)
        except FleetRejected as exc:
            self.drop(exc.reason, exc.detail)
            return False

    def add(self, kf: SharedKeyframe) -> bool:
        """Store another robot's keyframe (FleetRejected naming why not); False for our own."""
        if kf.robot_id == self.robot_id:
            if kf.session == self.session:
                self.stats.count("fleet_own_ignored")
                return False
            raise FleetRejected("fleet_robot_id_conflict", f"robot_id {kf.robot_id!r} from session {kf.session}")
        if kf.model_family != self.family:
            raise FleetRejected("fleet_model_family_mismatch", f"{kf.robot_id}: {kf.model_family[:80]!r}, "
                                f"this node {self.family!r}")
        if kf.descriptor.shape != (self.dim,):
            raise FleetRejected("fleet_descriptor_dim_mismatch", f"{kf.robot_id}: {kf.descriptor.shape[0]}, "
                                f"this node {self.dim}")
        with self._lock:
            r = self._robots.get(kf.robot_id)
            if r is None:
                if len(self._robots) >= self.max_robots:
                    raise FleetRejected("fleet_too_many_robots", f"{kf.robot_id!r}: already {self.max_robots}")
                r = self._robots[kf.robot_id] = _Robot(kf.session, self.dim, self.max_per_robot)
            elif kf.session != r.session:
                if kf.session in r.retired:
                    raise FleetRejected("fleet_replayed", f"{kf.robot_id}: keyframe {kf.keyframe_id} of "
                                        f"session {kf.session}, which it left")
                self.stats.count("fleet_robot_restarts")
                self.stats.count("fleet_evicted", r.restart(kf.session))
            if kf.keyframe_id in r.slot:
                raise FleetRejected("fleet_duplicate", f"{kf.robot_id}: keyframe {kf.keyframe_id}")
            if kf.keyframe_id <= r.newest:
                raise FleetRejected("fleet_replayed", f"{kf.robot_id}: keyframe {kf.keyframe_id}, newest "
                                    f"{r.newest}")
            # sequence 0: a keyframe not sent through a store (unsequenced); with a key every message is
            if (kf.sequence or self.key is not None) and kf.sequence <= r.sequence:
                raise FleetRejected("fleet_replayed", f"{kf.robot_id}: message {kf.sequence}, last {r.sequence}")
            if kf.nbytes > self.max_bytes_per_robot:
                raise FleetRejected("fleet_too_large", f"{kf.robot_id}: keyframe {kf.keyframe_id} of {kf.nbytes} "
                                    f"bytes")
            self._arrivals += 1
            evicted = r.add(kf, self._arrivals)
            while r.bytes > self.max_bytes_per_robot:   # this robot's bound first, then the fleet's
                r.evict_oldest()
                evicted += 1
            while sum(x.bytes for x in self._robots.values()) > self.max_bytes:
                oldest = min((x for x in self._robots.values() if len(x)), key=lambda x: x.oldest_arrival())
                oldest.evict_oldest()
                evicted += 1
        if evicted:
            self.stats.count("fleet_evicted", evicted)
        self.stats.count("fleet_keyframes")
        return True

    # ---------------------------------------------------------------- queries (worker thread)
    def query(self, descriptor: np.ndarray, env: str) -> list[tuple[Match, SharedKeyframe]]:
        """The ``top_k`` most similar other robots' keyframes (cosine >= min_similarity), best first."""
        q = np.asarray(descriptor, np.float32)
        q = q / max(float(np.linalg.norm(q)), 1e-12)
        found: list[tuple[float, SharedKeyframe]] = []
        with self._lock:
            for r in self._robots.values():
                n = len(r.rows)
                if n == 0:
                    continue
                sims = r.desc[:n] @ q
                if self.within_environment or r.free:  # freed rows (evicted) never match
                    sims = np.where([kf is not None and (not self.within_environment or kf.environment == env)
                                     for kf in r.rows], sims, -np.inf)
                k = min(self.top_k, n)
                best = np.argpartition(-sims, k - 1)[:k]
                found += [(float(sims[i]), r.rows[i]) for i in best if sims[i] >= self.min_similarity
                          and r.rows[i] is not None]
        found.sort(key=lambda x: -x[0])
        return [(Match(kf.keyframe_id, kf.stamp_ns * 1e-9, s), kf) for s, kf in found[:self.top_k]]

    # ---------------------------------------------------------------- outgoing
    def own_keyframe(self, keyframe_id: int, stamp_ns: int, frame_id: str, env: str, descriptor: np.ndarray,
                     model_version: int) -> None:
        """An own keyframe (worker thread): shared now, or once its features exist (:meth:`own_features`)."""
        kf = SharedKeyframe(self.robot_id, self.session, int(keyframe_id), int(stamp_ns), frame_id, env,
                            self.family, int(model_version), np.asarray(descriptor, np.float32).copy())
        if not (self.await_features and self.share_features):
            self._share(kf)
            return
        with self._lock:
            self._pending[kf.keyframe_id] = kf
            lost = []
            while len(self._pending) > self._pending_size:
                lost.append(self._pending.popitem(last=False)[1])
        for old in lost:  # its verification never came (queue full, error): shared without features
            self.stats.count("fleet_shared_without_features")
            self._share(old)

    def own_features(self, keyframe_id: int, features: LocalFeatures | None, K: np.ndarray | None) -> None:
        """The verification thread has the keyframe's features (None: none) and K at their image size."""
        with self._lock:
            kf = self._pending.pop(int(keyframe_id), None)
        if kf is None:
            return
        if features is not None and K is not None:
            kf = dataclasses.replace(kf, features=features, K=np.asarray(K, np.float64))
        else:
            self.stats.count("fleet_shared_without_features")
        self._share(kf)

    def _share(self, kf: SharedKeyframe) -> None:
        with self._lock:
            self._sequence += 1
            kf = dataclasses.replace(kf, sequence=self._sequence)
        self.on_share(kf)
        self.stats.count("fleet_shared")

    def to_message(self, kf: SharedKeyframe, msg):
        """``msg`` (an airloop_msgs/SharedKeyframe) filled from ``kf`` and signed with the fleet key if any."""
        encode(kf, msg)
        if self.key is not None:
            from .fleet_auth import sign

            sign(self.key, msg)
        return msg

    # ---------------------------------------------------------------- status
    def view(self) -> dict:
        with self._lock:
            robots = {name: len(r) for name, r in sorted(self._robots.items())}
            stored = sum(r.bytes for r in self._robots.values())
        return {"fleet_robot_id": self.robot_id, "fleet_session": self.session, "fleet_model_family": self.family,
                "fleet_robots": robots, "fleet_authenticated": self.key is not None, "fleet_bytes": stored}
