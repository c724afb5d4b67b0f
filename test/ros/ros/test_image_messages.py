"""Message wrappers of airloop_core.images: Image / CompressedImage fields in, RGB out; resize, thumbnails.

The decoder itself (every encoding, every reason, the bomb) is tested in test/core/test_images.py.
"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from airloop_ros.ros.image_messages import (
    REASONS,
    ImageDecodeError,
    compressed_msg_to_rgb,
    image_msg_to_rgb,
)

# A 2x3 RGB image with distinct channel values per pixel.
RGB = np.array(
    [[[10, 20, 30], [40, 50, 60], [70, 80, 90]],
     [[100, 110, 120], [130, 140, 150], [160, 170, 180]]], dtype=np.uint8)


def raw(encoding, payload: bytes, h=2, w=3, step=None, big=False):
    return SimpleNamespace(height=h, width=w, encoding=encoding, step=step, data=payload, is_bigendian=big)


def test_rgb8_bgr8_rgba8_bgra8_decode_to_the_same_rgb():
    rgba = np.concatenate([RGB, np.full((2, 3, 1), 255, np.uint8)], axis=2)
    bgr = RGB[:, :, ::-1]
    bgra = np.concatenate([bgr, np.full((2, 3, 1), 7, np.uint8)], axis=2)
    cases = {"rgb8": (RGB, 9), "bgr8": (bgr, 9), "rgba8": (rgba, 12), "bgra8": (bgra, 12)}
    for enc, (arr, step) in cases.items():
        out = image_msg_to_rgb(raw(enc, np.ascontiguousarray(arr).tobytes(), step=step))
        assert out.dtype == np.uint8 and out.shape == (2, 3, 3), enc
        np.testing.assert_array_equal(out, RGB, err_msg=enc)


@pytest.mark.parametrize(
    "kwargs, reason",
    [
        (dict(encoding="yuv444"), "unknown_encoding"),
        (dict(encoding="32FC1"), "unknown_encoding"),
        (dict(h=0), "zero_size"),
        (dict(w=0), "zero_size"),
        (dict(payload=b""), "zero_size"),
        (dict(step=8), "step_mismatch"),
        (dict(payload=RGB.tobytes()[:-1]), "truncated"),
        (dict(payload=RGB.tobytes() + b"\0"), "size_mismatch"),
        (dict(step=10), "truncated"),  # claims padding the data does not have
    ],
)
def test_bad_raw_images_raise_with_reason(kwargs, reason):
    args = dict(encoding="rgb8", payload=RGB.tobytes(), h=2, w=3, step=9)
    args.update(kwargs)
    with pytest.raises(ImageDecodeError) as ei:
        image_msg_to_rgb(raw(args["encoding"], args["payload"], args["h"], args["w"], args["step"]))
    assert ei.value.reason == reason
    assert reason in str(ei.value)
    assert isinstance(ei.value, ValueError)


def test_reason_codes_are_documented():
    with pytest.raises(KeyError):
        ImageDecodeError("made_up", "x")
    assert set(REASONS) >= {"unknown_encoding", "zero_size", "step_mismatch", "truncated",
                            "size_mismatch", "corrupt_compressed"}


def _png(img_rgb):
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def test_compressed_png_roundtrip_exact_and_jpeg_close():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)
    out = compressed_msg_to_rgb(SimpleNamespace(format="png", data=_png(img)))
    np.testing.assert_array_equal(out, img)  # lossless, and channel order restored to RGB
    smooth = np.zeros((16, 24, 3), np.uint8)
    smooth[..., 0] = 200  # pure red: a BGR/RGB swap would put 200 in channel 2
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    out = compressed_msg_to_rgb(SimpleNamespace(format="rgb8; jpeg compressed bgr8", data=jpg.tobytes()))
    assert abs(int(out[..., 0].mean()) - 200) < 5 and out[..., 2].mean() < 10


def test_compressed_grey_png_becomes_three_channels():
    g = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    ok, buf = cv2.imencode(".png", g)
    out = compressed_msg_to_rgb(SimpleNamespace(format="mono8; png compressed mono8", data=buf.tobytes()))
    assert out.shape == (3, 4, 3)
    np.testing.assert_array_equal(out[:, :, 1], g)


@pytest.mark.parametrize(
    "fmt, data, reason",
    [
        ("jpeg", b"", "zero_size"),
        ("jpeg", b"\xff\xd8\xff\xe0 definitely not a jpeg", "corrupt_compressed"),
        ("png", b"\x89PNG\r\n\x1a\n" + b"\0" * 20, "corrupt_compressed"),
        ("png", b"random bytes", "corrupt_compressed"),
        ("16UC1; compressedDepth png", b"\0" * 20, "unsupported_format"),
    ],
)
def test_bad_compressed_raise_with_reason(fmt, data, reason):
    with pytest.raises(ImageDecodeError) as ei:
        compressed_msg_to_rgb(SimpleNamespace(format=fmt, data=data))
    assert ei.value.reason == reason


def test_truncated_png_is_corrupt():
    img = np.full((32, 32, 3), 77, np.uint8)
    data = _png(img)
    with pytest.raises(ImageDecodeError) as ei:
        compressed_msg_to_rgb(SimpleNamespace(format="png", data=data[: len(data) // 2]))
    assert ei.value.reason == "corrupt_compressed"


def test_real_sensor_msgs_image_decodes():
    from sensor_msgs.msg import CompressedImage, Image
    m = Image(height=2, width=3, encoding="bgr8", step=9, data=RGB[:, :, ::-1].tobytes())
    np.testing.assert_array_equal(image_msg_to_rgb(m), RGB)
    c = CompressedImage(format="png", data=_png(RGB))
    np.testing.assert_array_equal(compressed_msg_to_rgb(c), RGB)
