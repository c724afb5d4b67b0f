"""airloop_core.images: raw, compressed and depth decoding against hand-built pixels; bombs refused unread."""

from __future__ import annotations

import array
import struct
import zlib

import cv2
import numpy as np
import pytest

from airloop_core import images
from airloop_core.images import (
    REASONS,
    ImageDecodeError,
    compressed_size,
    decode_compressed,
    decode_depth,
    decode_raw,
)

RGB = np.array(
    [[[10, 20, 30], [40, 50, 60], [70, 80, 90]],
     [[100, 110, 120], [130, 140, 150], [160, 170, 180]]], dtype=np.uint8)


def _reason(call) -> str:
    with pytest.raises(ImageDecodeError) as ei:
        call()
    assert ei.value.reason in REASONS and ei.value.reason in str(ei.value)
    return ei.value.reason


def test_output_is_a_writable_copy_not_a_view_of_the_data():
    payload = bytearray(RGB.tobytes())
    out = decode_raw("rgb8", 3, 2, 9, False, payload)
    assert out.flags.writeable and out.flags.c_contiguous
    payload[0] = 99
    assert out[0, 0, 0] == 10


def test_row_padding_is_skipped():
    padded = np.zeros((2, 12), np.uint8)
    padded[:, :9] = RGB.reshape(2, 9)
    padded[:, 9:] = 222  # padding bytes must not leak into pixels
    np.testing.assert_array_equal(decode_raw("rgb8", 3, 2, 12, False, padded.tobytes()), RGB)


def test_mono8_replicates_grey_or_keeps_it():
    g = np.array([[0, 128, 255], [1, 2, 3]], np.uint8)
    out = decode_raw("mono8", 3, 2, 3, False, g.tobytes())
    assert out.shape == (2, 3, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[:, :, c], g)
    np.testing.assert_array_equal(decode_raw("8UC1", 3, 2, 3, False, g.tobytes()), out)
    kept = decode_raw("mono8", 3, 2, 3, False, g, keep_mono=True)  # numpy input too
    assert kept.shape == (2, 3)
    np.testing.assert_array_equal(kept, g)


@pytest.mark.parametrize("big", [False, True])
def test_mono16_scales_full_range_and_honours_endianness(big):
    v = np.array([[0, 257, 65535], [128, 129, 32896]], dtype=np.uint16)
    out = decode_raw("mono16", 3, 2, 6, big, v.astype(">u2" if big else "<u2").tobytes())
    # round(v / 257) by hand: 0, 1, 255, round(0.498)=0, round(0.502)=1, 128
    expect = np.array([[0, 1, 255], [0, 1, 128]], np.uint8)
    np.testing.assert_array_equal(out[:, :, 0], expect)
    np.testing.assert_array_equal(out[:, :, 2], expect)


def test_array_typed_data_from_rclpy_is_accepted():
    np.testing.assert_array_equal(decode_raw("rgb8", 3, 2, 9, False, array.array("B", RGB.tobytes())), RGB)


def test_too_large_is_refused_before_reading_data():
    # The data is far too short for the claim: too_large must win, so nothing was read.
    assert _reason(lambda: decode_raw("mono8", 100_000, 100_000, 100_000, False, b"\0")) == "too_large"
    assert _reason(lambda: decode_raw("mono8", 100, 100, 100, False, b"\0" * 10000, max_pixels=9999)) == "too_large"


def _png(img_bgr) -> bytes:
    ok, buf = cv2.imencode(".png", img_bgr)
    assert ok
    return buf.tobytes()


def _bomb_png(width: int, height: int) -> bytes:
    """A valid grey PNG of width x height zeros, built row by row (small on disk, huge decoded)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    comp = zlib.compressobj(9)
    row = bytes(width + 1)  # filter byte 0 + a row of zeros
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def test_decompression_bomb_is_refused_from_its_header_without_decoding(monkeypatch):
    bomb = _bomb_png(16000, 16000)
    assert len(bomb) < 1_000_000  # small on disk: 256 M pixels declared
    assert compressed_size(bomb) == ("png", 16000, 16000)

    def no_decode(*_a, **_k):
        raise AssertionError("cv2.imdecode must not run on a payload whose header is over the limit")

    monkeypatch.setattr(images.cv2, "imdecode", no_decode)
    with pytest.raises(ImageDecodeError) as ei:
        decode_compressed("png", bomb)
    assert ei.value.reason == "too_large" and "16000x16000" in str(ei.value)


def test_jpeg_size_comes_from_its_frame_header_and_over_limit_is_refused(monkeypatch):
    img = np.zeros((48, 80, 3), np.uint8)
    img[:, :40, 2] = 200  # red half in BGR
    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    jpg = jpg.tobytes()
    assert compressed_size(jpg) == ("jpeg", 48, 80)
    out = decode_compressed("rgb8; jpeg compressed bgr8", jpg)
    assert out.shape == (48, 80, 3) and out[:, :30, 0].min() > 180 and out[:, :30, 2].max() < 30
    monkeypatch.setattr(images.cv2, "imdecode", lambda *a, **k: pytest.fail("decoded"))
    assert _reason(lambda: decode_compressed("jpeg", jpg, max_pixels=48 * 80 - 1)) == "too_large"


def test_png_roundtrip_exact_and_mono_kept_on_request():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_compressed("png", _png(bgr)), bgr[:, :, ::-1])
    g = (np.arange(12, dtype=np.uint8).reshape(3, 4) * 20)
    grey = _png(g)
    assert decode_compressed("mono8; png compressed mono8", grey).shape == (3, 4, 3)
    np.testing.assert_array_equal(decode_compressed("mono8; png compressed mono8", grey, keep_mono=True), g)


def test_header_that_lies_about_its_size_is_corrupt():
    data = bytearray(_png(np.full((8, 8, 3), 5, np.uint8)))
    data[16:24] = struct.pack(">II", 4, 4)  # IHDR says 4x4 (its CRC now wrong): must not pass as 4x4
    assert _reason(lambda: decode_compressed("png", bytes(data))) == "corrupt_compressed"


@pytest.mark.parametrize(
    "data, reason",
    [
        (b"", "zero_size"),
        (b"BM this is a bitmap", "corrupt_compressed"),
        (b"\x89PNG\r\n\x1a\n" + b"\0" * 20, "corrupt_compressed"),
        (b"\xff\xd8\xff\xda\x00\x02", "corrupt_compressed"),  # scan before any frame header
        (b"\xff\xd8\xff\xc0\x00\x0b\x08\x00\x00\x00\x10\x01", "unsupported_format"),  # DNL height
    ],
)
def test_bad_compressed_headers(data, reason):
    assert _reason(lambda: decode_compressed("jpeg", data)) == reason


def test_depth_32fc1_metres_16uc1_millimetres_and_the_validity_mask():
    m = np.array([[1.5, np.nan, 0.0], [-2.0, np.inf, 1000.0]], np.float32)
    d = decode_depth("32FC1", 3, 2, 12, False, m.astype("<f4").tobytes())
    np.testing.assert_array_equal(d.metres, m)
    assert d.metres.dtype == np.float32
    np.testing.assert_array_equal(d.valid, [[True, False, False], [False, False, True]])
    big = decode_depth("32FC1", 3, 2, 12, True, m.astype(">f4").tobytes())
    np.testing.assert_array_equal(big.metres, m)
    mm = np.array([[1500, 0, 65535], [1, 250, 0]], np.uint16)
    padded = np.zeros((2, 8), np.uint8)
    padded[:, :6] = mm.astype("<u2").view(np.uint8).reshape(2, 6)
    d = decode_depth("16UC1", 3, 2, 8, False, padded.tobytes())
    np.testing.assert_allclose(d.metres, mm.astype(np.float64) / 1000.0, rtol=1e-6)
    np.testing.assert_array_equal(d.valid, [[True, False, True], [True, True, False]])


@pytest.mark.parametrize(
    "args, reason",
    [
        (("rgb8", 3, 2, 12, False, bytes(24)), "depth_encoding"),
        (("mono16", 3, 2, 6, False, bytes(12)), "depth_encoding"),
        (("32FC1", 3, 2, 12, False, bytes(23)), "truncated"),
        (("32FC1", 3, 2, 12, False, bytes(25)), "size_mismatch"),
        (("32FC1", 3, 2, 8, False, bytes(16)), "step_mismatch"),
        (("16UC1", 0, 2, 0, False, bytes(4)), "zero_size"),
        (("16UC1", 50_000, 50_000, 100_000, False, bytes(4)), "too_large"),
    ],
)
def test_bad_depth_raises_with_reason(args, reason):
    assert _reason(lambda: decode_depth(*args)) == reason


def test_every_reason_is_documented_and_unknown_ones_refused():
    with pytest.raises(KeyError):
        ImageDecodeError("made_up", "x")
    assert {"too_large", "corrupt_compressed", "depth_encoding", "unsupported_format"} <= set(REASONS)
