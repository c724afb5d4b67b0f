"""sensor_msgs Image / CompressedImage messages -> RGB ``uint8 (H, W, 3)`` or depth, resizing, thumbnails.

The decoding itself is :mod:`airloop_core.images` (one decoder for the node and
the bag tools); these wrappers read the message fields, so they take real
messages or any object with those attributes. Every rejection raises
:class:`ImageDecodeError` whose ``reason`` is one of :data:`REASONS`; the node
counts drops per reason in its diagnostics.
"""

from __future__ import annotations

import cv2
import numpy as np

from airloop_core.images import (
    DEFAULT_MAX_PIXELS,
    REASONS,
    DepthImage,
    ImageDecodeError,
    decode_compressed,
    decode_compressed_depth,
    decode_depth,
    decode_raw,
)

__all__ = [
    "REASONS",
    "ImageDecodeError",
    "image_msg_to_rgb",
    "compressed_msg_to_rgb",
    "depth_msg_to_depth",
    "resize_rgb",
    "encode_thumbnail",
    "decode_thumbnail",
]


def image_msg_to_rgb(msg, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """RGB uint8 of a ``sensor_msgs/Image``."""
    return decode_raw(msg.encoding, msg.width, msg.height, msg.step, bool(msg.is_bigendian), msg.data,
                       max_pixels=max_pixels)


def compressed_msg_to_rgb(msg, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """RGB uint8 of a ``sensor_msgs/CompressedImage`` (PNG / JPEG; size checked from the header first)."""
    return decode_compressed(getattr(msg, "format", ""), msg.data, max_pixels=max_pixels)


def depth_msg_to_depth(msg, max_pixels: int = DEFAULT_MAX_PIXELS) -> DepthImage:
    """Metres and validity of a depth ``sensor_msgs/Image`` (32FC1 / 16UC1) or of a ``CompressedImage`` from
    image_transport's compressedDepth plugin (told apart by its ``format`` field)."""
    if hasattr(msg, "format"):
        return decode_compressed_depth(msg.format, msg.data, max_pixels=max_pixels)
    return decode_depth(msg.encoding, msg.width, msg.height, msg.step, bool(msg.is_bigendian), msg.data,
                        max_pixels=max_pixels)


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
