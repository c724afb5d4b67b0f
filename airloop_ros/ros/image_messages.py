"""sensor_msgs Image / CompressedImage messages -> RGB ``uint8 (H, W, 3)`` or depth.

The decoding itself is :mod:`airloop_core.images` (one decoder for the node and
the bag tools); these wrappers read the message fields, so they take real
messages or any object with those attributes. Every rejection raises
:class:`ImageDecodeError` whose ``reason`` is one of :data:`REASONS`; the node
counts drops per reason in its diagnostics.
"""

from __future__ import annotations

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
