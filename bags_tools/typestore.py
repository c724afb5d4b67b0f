"""ROS 2 Jazzy message types: build messages from arrays and read arrays back.

All bags this project writes use the rosbags typestore ``Stores.ROS2_JAZZY``
(CDR serialisation is rosbags' job; nothing here hand-writes bytes). The
builders take the project's conventions (float seconds, ``[x,y,z,qx,qy,qz,qw]``
poses, ``uint8`` RGB / mono frames, float32 metre depth) and return typestore
message objects; the readers do the inverse.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from airloop_core.images import decode_compressed, decode_depth, decode_raw

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
STRING = "std_msgs/msg/String"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

@lru_cache(maxsize=1)
def jazzy():
    """The (cached) rosbags typestore of ROS 2 Jazzy message definitions."""
    return get_typestore(Stores.ROS2_JAZZY)


def _t(name: str):
    return jazzy().types[name]


def stamp_to_ns(stamp: float) -> int:
    """Float seconds -> integer nanoseconds (rounded, so 0.1 s -> 100000000)."""
    s = float(stamp)
    if not np.isfinite(s) or s < 0:
        raise ValueError(f"stamp must be a finite non-negative number of seconds, got {stamp!r}")
    return int(round(s * 1e9))


def ns_to_stamp(ns: int) -> float:
    """Integer nanoseconds -> float seconds."""
    return int(ns) / 1e9


def time_msg(ns: int):
    """builtin_interfaces/Time of integer nanoseconds."""
    ns = int(ns)
    return _t("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_ns(t) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def header(ns: int, frame_id: str):
    return _t("std_msgs/msg/Header")(stamp=time_msg(ns), frame_id=str(frame_id))


def _validate_frame(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got dtype {img.dtype}")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"image must have shape (H, W, 3) RGB or (H, W) mono, got {img.shape}")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f"image is empty: shape {img.shape}")
    return np.ascontiguousarray(img)


def image_msg(image: np.ndarray, ns: int, frame_id: str):
    """sensor_msgs/Image: (H, W, 3) uint8 -> rgb8, (H, W) uint8 -> mono8."""
    img = _validate_frame(image)
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else 3
    return _t(IMAGE)(
        header=header(ns, frame_id),
        height=h,
        width=w,
        encoding="mono8" if ch == 1 else "rgb8",
        is_bigendian=0,
        step=w * ch,
        data=img.reshape(-1).view(np.uint8).copy(),
    )


def compressed_image_msg(image: np.ndarray, ns: int, frame_id: str, fmt: str = "png"):
    """sensor_msgs/CompressedImage (lossless PNG or lossy JPEG).

    ``format`` follows image_transport's compressed plugin: ``"rgb8; png
    compressed bgr8"`` (the payload is what cv2.imencode makes of BGR).
    """
    if fmt not in ("png", "jpeg"):
        raise ValueError(f"compressed image format must be 'png' or 'jpeg', got {fmt!r}")
    img = _validate_frame(image)
    if img.ndim == 3:
        src, enc_as, payload = "rgb8", "bgr8", cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    else:
        src, enc_as, payload = "mono8", "mono8", img
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", payload, params)
    if not ok:
        raise ValueError(f"cv2 could not encode a {img.shape} image as {fmt}")
    return _t(COMPRESSED_IMAGE)(
        header=header(ns, frame_id),
        format=f"{src}; {fmt} compressed {enc_as}",
        data=np.frombuffer(buf.tobytes(), dtype=np.uint8).copy(),
    )


def depth_msg(depth: np.ndarray, ns: int, frame_id: str):
    """sensor_msgs/Image 32FC1 (metres, little endian) of a float (H, W) array."""
    d = np.asarray(depth)
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
        raise ValueError(f"depth must be a float (H, W) array, got {d.dtype} {d.shape}")
    d = np.ascontiguousarray(d, dtype="<f4")
    h, w = d.shape
    return _t(IMAGE)(
        header=header(ns, frame_id),
        height=h,
        width=w,
        encoding="32FC1",
        is_bigendian=0,
        step=w * 4,
        data=d.reshape(-1).view(np.uint8).copy(),
    )


def camera_info_msg(K: np.ndarray, width: int, height: int, ns: int, frame_id: str):
    """sensor_msgs/CameraInfo of a pinhole K (no distortion): P = [K | 0], R = I."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
    P = np.zeros((3, 4))
    P[:, :3] = K
    return _t(CAMERA_INFO)(
        header=header(ns, frame_id),
        height=int(height),
        width=int(width),
        distortion_model="plumb_bob",
        d=np.zeros(5, dtype=np.float64),
        k=K.reshape(-1).copy(),
        r=np.eye(3).reshape(-1),
        p=P.reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=_t("sensor_msgs/msg/RegionOfInterest")(
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def _pose_msg(pose7: np.ndarray):
    p = np.asarray(pose7, dtype=np.float64)
    return _t("geometry_msgs/msg/Pose")(
        position=_t("geometry_msgs/msg/Point")(x=p[0], y=p[1], z=p[2]),
        orientation=_t("geometry_msgs/msg/Quaternion")(x=p[3], y=p[4], z=p[5], w=p[6]),
    )


def _vector(values, n: int, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if v.size != n or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be {n} finite numbers, got shape {v.shape}"
                         + ("" if v.size != n else " with NaN/inf"))
    return v.reshape(-1).copy()


def odometry_msg(pose7: np.ndarray, ns: int, frame_id: str, child_frame_id: str,
                 pose_covariance=None, twist=None, twist_covariance=None):
    """nav_msgs/Odometry with the pose and, when given, its 6x6 covariance (ROS order
    x y z rot_x rot_y rot_z), the body-frame twist ``[vx vy vz wx wy wz]`` and its 6x6
    covariance; what is not given is written as zeros (ROS's "unknown")."""
    vec = _t("geometry_msgs/msg/Vector3")
    zeros = np.zeros(36, dtype=np.float64)
    pc = zeros if pose_covariance is None else _vector(pose_covariance, 36, "odometry pose covariance")
    tw = np.zeros(6) if twist is None else _vector(twist, 6, "odometry twist")
    tc = zeros.copy() if twist_covariance is None else _vector(twist_covariance, 36, "odometry twist covariance")
    return _t(ODOMETRY)(
        header=header(ns, frame_id),
        child_frame_id=str(child_frame_id),
        pose=_t("geometry_msgs/msg/PoseWithCovariance")(pose=_pose_msg(pose7), covariance=pc),
        twist=_t("geometry_msgs/msg/TwistWithCovariance")(
            twist=_t("geometry_msgs/msg/Twist")(
                linear=vec(x=tw[0], y=tw[1], z=tw[2]), angular=vec(x=tw[3], y=tw[4], z=tw[5])
            ),
            covariance=tc,
        ),
    )


def pose_stamped_msg(pose7: np.ndarray, ns: int, frame_id: str):
    return _t(POSE_STAMPED)(header=header(ns, frame_id), pose=_pose_msg(pose7))


def string_msg(text: str):
    return _t(STRING)(data=str(text))


def tf_message(transforms, ns: int):
    """tf2_msgs/TFMessage of ``(parent, child, pose7)`` edges (the child's pose in the parent), stamped ``ns``."""
    vec, quat = _t("geometry_msgs/msg/Vector3"), _t("geometry_msgs/msg/Quaternion")
    out = []
    for parent, child, pose7 in transforms:
        p = _vector(pose7, 7, f"transform {parent} -> {child}")
        out.append(_t("geometry_msgs/msg/TransformStamped")(
            header=header(ns, parent), child_frame_id=str(child),
            transform=_t("geometry_msgs/msg/Transform")(translation=vec(x=p[0], y=p[1], z=p[2]),
                                                         rotation=quat(x=p[3], y=p[4], z=p[5], w=p[6]))))
    return _t(TF_MESSAGE)(transforms=out)


# ---------------------------------------------------------------- readers


def pose_from_msg(pose) -> np.ndarray:
    """``[x,y,z,qx,qy,qz,qw]`` of a geometry_msgs/Pose."""
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)


def odometry_extras_from_msg(msg) -> dict[str, np.ndarray]:
    """The parts of a nav_msgs/Odometry beyond its pose that are known (not all zero):
    ``odom_pose_covariance`` (6, 6), ``odom_twist`` (6,) and ``odom_twist_covariance`` (6, 6)."""
    t = msg.twist.twist
    parts = {
        "odom_pose_covariance": np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6),
        "odom_twist": np.array([t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z],
                               dtype=np.float64),
        "odom_twist_covariance": np.asarray(msg.twist.covariance, dtype=np.float64).reshape(6, 6),
    }
    return {k: v.copy() for k, v in parts.items() if np.any(v)}


def image_from_msg(msg) -> np.ndarray:
    """uint8 frame of a sensor_msgs/Image: colour -> (H, W, 3) RGB, grey -> (H, W) (kept as stored).

    Decoding and its rejections (:class:`~airloop_core.images.ImageDecodeError`,
    a ValueError with a reason) are :func:`airloop_core.images.decode_raw`'s.
    """
    return decode_raw(msg.encoding, msg.width, msg.height, msg.step, msg.is_bigendian, msg.data, keep_mono=True)


def compressed_image_from_msg(msg) -> np.ndarray:
    """uint8 frame of a sensor_msgs/CompressedImage ((H, W, 3) RGB, or (H, W) for a mono8 format)."""
    return decode_compressed(msg.format, msg.data, keep_mono=True)


def depth_from_msg(msg) -> np.ndarray:
    """float32 (H, W) metres of a 32FC1 (metres) or 16UC1 (millimetres) sensor_msgs/Image."""
    return decode_depth(msg.encoding, msg.width, msg.height, msg.step, msg.is_bigendian, msg.data).metres


def K_from_camera_info(msg) -> np.ndarray:
    return np.asarray(msg.k, dtype=np.float64).reshape(3, 3).copy()
