"""Keyframe thumbnails: the JPEG an image is kept as in the keyframe store, for re-embedding."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["decode_thumbnail", "encode_thumbnail"]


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
