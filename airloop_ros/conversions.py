"""sensor_msgs Image / CompressedImage payloads -> RGB ``uint8 (H, W, 3)`` arrays.

ROS-free on purpose: the functions read only the message fields (``height``,
``width``, ``encoding``, ``step``, ``is_bigendian``, ``data`` / ``format``,
``data``), so they take real messages or any object with those attributes.

Every rejection raises :class:`ImageDecodeError` whose ``reason`` is one of
:data:`REASONS`; the node counts drops per reason in its diagnostics.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "REASONS",
    "ImageDecodeError",
    "decode_raw",
    "image_msg_to_rgb",
    "compressed_msg_to_rgb",
    "resize_rgb",
    "encode_thumbnail",
    "decode_thumbnail",
]

# reason code -> what it means (also the diagnostics key suffix).
REASONS = {
    "unknown_encoding": "Image.encoding is not one this node decodes",
    "zero_size": "height, width or data length is zero",
    "too_large": "height * width exceeds the configured maximum",
    "step_mismatch": "Image.step is smaller than one row of pixels",
    "truncated": "data is shorter than step * height",
    "size_mismatch": "data is longer than step * height",
    "unsupported_format": "CompressedImage.format names a payload this node does not decode",
    "corrupt_compressed": "the compressed payload did not decode",
}

# encoding -> (channels, bytes per channel); 8UC1/16UC1 are the generic aliases
# cameras publish for mono8/mono16.
_ENCODINGS = {
    "mono8": (1, 1),
    "8uc1": (1, 1),
    "mono16": (1, 2),
    "16uc1": (1, 2),
    "rgb8": (3, 1),
    "bgr8": (3, 1),
    "rgba8": (4, 1),
    "bgra8": (4, 1),
}

# Enough for an 8K frame; bounds the memory one message can make us allocate.
DEFAULT_MAX_PIXELS = 8192 * 8192


class ImageDecodeError(ValueError):
    """An image message that cannot be turned into RGB; ``reason`` is a key of REASONS."""

    def __init__(self, reason: str, detail: str):
        if reason not in REASONS:
            raise KeyError(f"unknown image decode reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def _as_bytes(data) -> memoryview:
    # rclpy gives array('B') or bytes; numpy arrays also work.
    if isinstance(data, np.ndarray):
        return memoryview(np.ascontiguousarray(data, dtype=np.uint8))
    return memoryview(data).cast("B")


def decode_raw(
    height: int,
    width: int,
    encoding: str,
    step: int,
    data,
    is_bigendian: bool = False,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> np.ndarray:
    """Decode a raw ``sensor_msgs/Image`` payload to RGB uint8 ``(height, width, 3)``.

    Rows are ``step`` bytes apart (padding after ``width * channels * bytes`` is
    ignored); ``len(data)`` must equal ``step * height`` exactly. mono16 maps to
    8 bit by ``v8 = round(v16 / 257)`` (full 16-bit range -> full 8-bit range),
    honouring ``is_bigendian``. Grey images are replicated to three channels;
    alpha is dropped.
    """
    enc = str(encoding).strip().lower()
    if enc not in _ENCODINGS:
        raise ImageDecodeError("unknown_encoding", f"encoding {encoding!r} (supported: {sorted(_ENCODINGS)})")
    channels, depth = _ENCODINGS[enc]
    height, width, step = int(height), int(width), int(step)
    buf = _as_bytes(data)
    if height <= 0 or width <= 0 or len(buf) == 0:
        raise ImageDecodeError("zero_size", f"height={height} width={width} len(data)={len(buf)}")
    if height * width > max_pixels:
        raise ImageDecodeError("too_large", f"{height}x{width} > max_pixels={max_pixels}")
    row = width * channels * depth
    if step < row:
        raise ImageDecodeError("step_mismatch", f"step={step} < width*channels*bytes={row} ({encoding})")
    need = step * height
    if len(buf) < need:
        raise ImageDecodeError("truncated", f"len(data)={len(buf)} < step*height={need}")
    if len(buf) > need:
        raise ImageDecodeError("size_mismatch", f"len(data)={len(buf)} > step*height={need}")
    rows = np.frombuffer(buf, dtype=np.uint8).reshape(height, step)[:, :row]
    if depth == 2:
        dt = np.dtype(">u2" if is_bigendian else "<u2")
        px16 = np.ascontiguousarray(rows).view(dt).reshape(height, width)
        # (v + 128) // 257 == round(v / 257) for integers in [0, 65535].
        grey = ((px16.astype(np.uint32) + 128) // 257).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    px = rows.reshape(height, width, channels)
    if channels == 1:
        return np.repeat(px, 3, axis=2)
    # Always a copy: the result must not alias (or keep alive) the message's buffer.
    if enc in ("rgb8", "rgba8"):
        return px[:, :, :3].copy()
    return px[:, :, 2::-1].copy()  # bgr8/bgra8 -> rgb


def image_msg_to_rgb(msg, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """RGB uint8 of a ``sensor_msgs/Image`` (see :func:`decode_raw`)."""
    return decode_raw(
        msg.height, msg.width, msg.encoding, msg.step, msg.data, bool(msg.is_bigendian), max_pixels
    )


def compressed_msg_to_rgb(msg, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """RGB uint8 of a ``sensor_msgs/CompressedImage`` (JPEG / PNG / anything cv2 decodes).

    ``format`` follows image_transport: ``"jpeg"``, ``"png"`` or
    ``"<enc>; <codec> compressed <enc>"``. ``compressedDepth`` payloads (a
    header followed by a depth PNG) are refused: they are not camera images.
    (OpenCV itself refuses declared sizes above CV_IO_MAX_IMAGE_PIXELS, 2^30 by
    default, before allocating.)
    """
    fmt = str(getattr(msg, "format", "")).lower()
    if "compresseddepth" in fmt:
        raise ImageDecodeError("unsupported_format", f"format {msg.format!r} is a depth payload")
    buf = np.frombuffer(_as_bytes(msg.data), dtype=np.uint8)
    if buf.size == 0:
        raise ImageDecodeError("zero_size", "CompressedImage.data is empty")
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    except cv2.error as exc:  # cv2 raises on some malformed headers instead of returning None
        raise ImageDecodeError("corrupt_compressed", f"cv2.imdecode failed: {exc}") from None
    if img is None or img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
        raise ImageDecodeError("corrupt_compressed", f"{buf.size} bytes of format {msg.format!r} did not decode")
    if img.shape[0] * img.shape[1] > max_pixels:
        raise ImageDecodeError("too_large", f"{img.shape[0]}x{img.shape[1]} > max_pixels={max_pixels}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize_rgb(img: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Resize RGB uint8 to ``(h, w)``: INTER_AREA when shrinking (no aliasing), linear otherwise."""
    h, w = int(size_hw[0]), int(size_hw[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"resize size must be positive, got {size_hw}")
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"resize_rgb needs uint8 (H, W, 3), got {img.dtype} {img.shape}")
    if img.shape[:2] == (h, w):
        return img
    shrink = img.shape[0] >= h and img.shape[1] >= w
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def encode_thumbnail(img: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an RGB uint8 image (compact keyframe storage for re-embedding)."""
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"thumbnail quality must be in [1, 100], got {quality}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding of a {img.shape} image failed")
    return buf.tobytes()


def decode_thumbnail(data: bytes) -> np.ndarray:
    """RGB uint8 of :func:`encode_thumbnail` output."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"thumbnail of {len(data)} bytes did not decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
