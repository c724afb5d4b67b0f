"""The fleet's wire format: one robot's keyframe as ``airloop_msgs/SharedKeyframe`` carries it, checked.

:class:`SharedKeyframe` is a keyframe another robot can retrieve and verify against (descriptor as
half floats, keypoints, local descriptors, depths at the keypoints, colours, K); :func:`encode`
fills a message from one, :func:`decode` checks a received message alone (ids, strings,
descriptor, features: :class:`FleetRejected` naming the reason) and returns one. What depends on
the receiver (family, dimension, duplicates, sessions, the fleet key) is
:class:`airloop_ros.fleet.sharing.FleetStore`'s. :func:`model_family` names a descriptor model so that only
interchangeable ones are compared. No rclpy: messages are taken by their fields.
"""

from __future__ import annotations

import array
import dataclasses
import hashlib

import numpy as np

from airloop_core.rejection import ReasonError
from airloop_core.verification import LocalFeatures, check_intrinsics
from airloop_ros.ros.messages import stamp_to_ns
from airloop_ros.storage.database import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES, check_name, text_too_long

__all__ = ["FleetRejected", "MAX_ROBOT_ID_BYTES", "SharedKeyframe", "check_robot_id", "decode", "encode",
           "model_family", "robot_id_from_namespace"]

MAX_ROBOT_ID_BYTES = 64
MAX_MODEL_FAMILY_BYTES = 256
MAX_SHARED_FEATURES = 20000  # a keyframe with more keypoints is refused (ORB default 500)
MAX_IMAGE_SIDE = 16384
# local descriptor bytes per feature on the wire: orb raw, sift as half floats
_HALF = np.dtype("<f2")
_MAX_HALF_DEPTH_M = 60000.0
_WIRE = {"orb": (32, np.dtype(np.uint8)), "sift": (128, _HALF)}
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

    Stands in for a :class:`~airloop_ros.storage.database.KeyframeRecord` in a
    :class:`~airloop_ros.pipeline.records.Matches` pair (``id``, ``stamp_ns``, ``pose``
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
    stamp_ns = stamp_to_ns(msg.header.stamp)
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
