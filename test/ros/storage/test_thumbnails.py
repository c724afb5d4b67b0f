"""Keyframe thumbnails (airloop_ros.storage.database.thumbnails) of images resized as the node does."""

import numpy as np
import pytest

from airloop_core.images import resize_rgb
from airloop_ros.storage.database.thumbnails import decode_thumbnail, encode_thumbnail


def test_resize_and_thumbnail_roundtrip():
    img = np.zeros((40, 60, 3), np.uint8)
    img[:, 30:] = 255  # a vertical edge
    small = resize_rgb(img, (20, 30))
    assert small.shape == (20, 30, 3)
    assert small[:, :14].max() == 0 and small[:, 16:].min() == 255  # area averaging keeps halves
    assert resize_rgb(img, (40, 60)) is img
    big = resize_rgb(img, (80, 120))
    assert big.shape == (80, 120, 3)
    with pytest.raises(ValueError, match="positive"):
        resize_rgb(img, (0, 5))
    with pytest.raises(ValueError, match="uint8"):
        resize_rgb(img.astype(np.float32), (10, 10))
    thumb = encode_thumbnail(small, 95)
    back = decode_thumbnail(thumb)
    assert back.shape == small.shape
    assert np.abs(back.astype(int) - small.astype(int)).mean() < 6
    with pytest.raises(ValueError, match="quality"):
        encode_thumbnail(small, 0)
    with pytest.raises(ValueError, match="did not decode"):
        decode_thumbnail(b"junk")
