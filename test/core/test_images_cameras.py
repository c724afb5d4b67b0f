"""Camera driver encodings and image_transport's compressedDepth: each encoding built here by hand from a known
RGB image (BT.601 video-range YUV, Bayer mosaics from the top-left pixel as ROS names them, compressedDepth
as its plugin writes it) and decoded back; row padding honoured, odd sizes and bad payloads refused by reason."""

from __future__ import annotations

import struct
import zlib
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from airloop_core import images
from airloop_core.images import ENCODINGS, REASONS, ImageDecodeError, decode_compressed_depth, decode_raw
from airloop_ros.ros.image_messages import depth_msg_to_depth


def _reason(call) -> str:
    with pytest.raises(ImageDecodeError) as ei:
        call()
    assert ei.value.reason in REASONS and ei.value.reason in str(ei.value)
    return ei.value.reason


def _blocks(h=8, w=12, seed=0) -> np.ndarray:
    """RGB with one colour per 2x2 block: chroma subsampling and demosaicing lose nothing inside it."""
    rng = np.random.default_rng(seed)
    small = rng.integers(20, 236, (h // 2, w // 2, 3)).astype(np.uint8)
    return np.repeat(np.repeat(small, 2, 0), 2, 1)


def _ycbcr(rgb: np.ndarray) -> np.ndarray:
    """BT.601 video range (Y 16-235, Cb/Cr 16-240), what cv_bridge's and OpenCV's YUV conversions assume."""
    r, g, b = np.moveaxis(rgb.astype(np.float64) / 255.0, -1, 0)
    y = 16 + 65.481 * r + 128.553 * g + 24.966 * b
    cb = 128 - 37.797 * r - 74.203 * g + 112.0 * b
    cr = 128 + 112.0 * r - 93.786 * g - 18.214 * b
    return np.clip(np.rint(np.stack([y, cb, cr], -1)), 0, 255).astype(np.uint8)


def _pad(rows: np.ndarray, extra: int) -> tuple[bytes, int]:
    """Rows with ``extra`` padding bytes (0xEE: must never leak into pixels); (data, step)."""
    flat = rows.reshape(rows.shape[0], -1)
    out = np.full((flat.shape[0], flat.shape[1] + extra), 0xEE, np.uint8)
    out[:, :flat.shape[1]] = flat
    return out.tobytes(), out.shape[1]


def test_every_new_encoding_is_listed():
    assert {"8uc3", "8uc1", "mono16", "uyvy", "yuv422", "yuyv", "yuv422_yuy2", "nv12", "nv21", "bayer_rggb8",
            "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8"} <= set(ENCODINGS)


def test_8uc3_is_bgr8_as_cv_bridge_takes_it():
    rgb = _blocks()
    data = np.ascontiguousarray(rgb[:, :, ::-1]).tobytes()
    np.testing.assert_array_equal(decode_raw("8UC3", 12, 8, 36, False, data), rgb)
    grey = rgb[:, :, 0].copy()
    np.testing.assert_array_equal(decode_raw("8UC1", 12, 8, 12, False, grey.tobytes(), keep_mono=True), grey)


@pytest.mark.parametrize("encoding, order", [("uyvy", "UYVY"), ("yuv422", "UYVY"), ("yuyv", "YUYV"),
                                             ("yuv422_yuy2", "YUYV")])
@pytest.mark.parametrize("extra", [0, 6])
def test_packed_yuv422_round_trip(encoding, order, extra):
    rgb = _blocks()
    yuv = _ycbcr(rgb)
    h, w = rgb.shape[:2]
    packed = np.zeros((h, w // 2, 4), np.uint8)  # one macropixel per pixel pair
    y0, y1 = yuv[:, 0::2, 0], yuv[:, 1::2, 0]
    u, v = yuv[:, 0::2, 1], yuv[:, 0::2, 2]
    for k, c in enumerate(order):
        packed[:, :, k] = {"U": u, "V": v, "Y": y0 if order.index("Y") == k else y1}[c]
    data, step = _pad(packed, extra)
    out = decode_raw(encoding, w, h, step, False, data)
    assert out.shape == (h, w, 3) and out.dtype == np.uint8
    assert np.abs(out.astype(int) - rgb).max() <= 2
    assert _reason(lambda: decode_raw(encoding, w - 1, h, step, False, data)) == "odd_size"
    assert _reason(lambda: decode_raw(encoding, w, h, step, False, data[:-1])) == "truncated"


@pytest.mark.parametrize("encoding", ["nv12", "nv21"])
@pytest.mark.parametrize("extra", [0, 4])
def test_nv12_nv21_round_trip(encoding, extra):
    rgb = _blocks()
    yuv = _ycbcr(rgb)
    h, w = rgb.shape[:2]
    u, v = yuv[0::2, 0::2, 1], yuv[0::2, 0::2, 2]
    chroma = np.stack([u, v] if encoding == "nv12" else [v, u], -1).reshape(h // 2, w)
    data, step = _pad(np.vstack([yuv[:, :, 0], chroma]), extra)
    out = decode_raw(encoding, w, h, step, False, data)
    assert out.shape == (h, w, 3)
    assert np.abs(out.astype(int) - rgb).max() <= 2
    other = "nv21" if encoding == "nv12" else "nv12"  # swapped chroma is not the same image
    assert np.abs(decode_raw(other, w, h, step, False, data).astype(int) - rgb).max() > 20
    assert _reason(lambda: decode_raw(encoding, w, h - 1, step, False, data)) == "odd_size"
    assert _reason(lambda: decode_raw(encoding, w, h, step, False, data + b"\0")) == "size_mismatch"
    # the luma plane alone (step * height) is short by the chroma rows
    assert _reason(lambda: decode_raw(encoding, w, h, step, False, data[:step * h])) == "truncated"


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Bayer mosaic, ``pattern`` the 2x2 block from the top-left pixel in row-major order (ROS naming)."""
    m = np.zeros(rgb.shape[:2], np.uint8)
    for k, c in enumerate(pattern):
        r, col = divmod(k, 2)
        m[r::2, col::2] = rgb[r::2, col::2, "RGB".index(c)]
    return m


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GBRG", "GRBG"])
@pytest.mark.parametrize("extra", [0, 3])
def test_bayer_patterns_demosaic_to_the_right_colours(pattern, extra):
    rgb = np.zeros((12, 16, 3), np.uint8)
    rgb[:, :8] = (200, 100, 30)   # orange: R, G and B all different, so any swap shows
    rgb[:, 8:] = (20, 90, 210)    # blue
    data, step = _pad(_mosaic(rgb, pattern), extra)
    out = decode_raw(f"bayer_{pattern.lower()}8", 16, 12, step, False, data)
    assert out.shape == (12, 16, 3)
    inner = (slice(2, 10), np.r_[2:6, 10:14])  # away from the border and the colour edge
    np.testing.assert_array_equal(out[inner[0]][:, inner[1]], rgb[inner[0]][:, inner[1]])
    # the pattern read one pixel off (OpenCV's naming taken literally) swaps red and blue
    wrong = decode_raw(f"bayer_{pattern[::-1].lower()}8", 16, 12, step, False, data)
    assert np.abs(wrong[inner[0]][:, inner[1]].astype(int) - rgb[inner[0]][:, inner[1]]).max() > 100


# ---------------------------------------------------------------- compressedDepth
def _png16(values: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", values.astype(np.uint16))
    assert ok
    return buf.tobytes()


def _encode_16uc1(mm: np.ndarray) -> bytes:
    """What compressed_depth_image_transport writes for 16UC1: a header (format, unused quantisation), raw mm."""
    return struct.pack("<iff", 0, 0.0, 0.0) + _png16(mm)


def _encode_32fc1(z: np.ndarray, depth_max=10.0, quantization=100.0) -> tuple[bytes, float]:
    """Its 32FC1 coding: inverse depth v = A / z + B (truncated) for z < depth_max, else 0;
    A = q (q + 1), B = 1 - A / depth_max. Returns (payload, A)."""
    a = np.float32(quantization * (quantization + 1.0))
    b = np.float32(1.0 - a / np.float32(depth_max))
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(np.isfinite(z) & (z < depth_max) & (z > 0), a / z + b, 0.0)
    return struct.pack("<iff", 0, a, b) + _png16(np.clip(inv, 0, 65535).astype(np.uint16)), float(a)


@pytest.mark.parametrize("fmt", ["16UC1; compressedDepth png", "16UC1; compressedDepth", "16UC1"])
def test_compressed_depth_16uc1_is_millimetres(fmt):
    mm = np.array([[0, 1, 500, 1234], [65535, 2000, 0, 7]], np.uint16)
    d = decode_compressed_depth(fmt, _encode_16uc1(mm))
    assert d.metres.dtype == np.float32 and d.metres.shape == (2, 4)
    np.testing.assert_allclose(d.metres, mm.astype(np.float32) * np.float32(0.001))
    np.testing.assert_array_equal(d.valid, mm > 0)
    # the same array the raw path gives
    raw = images.decode_depth("16UC1", 4, 2, 8, False, mm.astype("<u2").tobytes())
    np.testing.assert_array_equal(d.metres, raw.metres)
    np.testing.assert_array_equal(d.valid, raw.valid)


def test_compressed_depth_32fc1_is_dequantised_inverse_depth():
    rng = np.random.default_rng(3)
    z = rng.uniform(0.3, 9.9, (30, 40)).astype(np.float32)
    z[0, :5] = np.nan     # no return
    z[1, :5] = 12.0       # beyond depth_max: coded 0
    payload, a = _encode_32fc1(z)
    d = decode_compressed_depth("32FC1; compressedDepth png", payload)
    ok = np.isfinite(z) & (z < 10.0)
    np.testing.assert_array_equal(d.valid, ok)
    assert np.isnan(d.metres[~ok]).all()
    # truncation quantises 1/z: the decoded depth lies at most one step z^2 / (A - z) beyond the true one
    err = d.metres[ok] - z[ok]
    assert np.all(err >= -1e-4) and np.all(err <= z[ok] ** 2 / (a - z[ok]) + 1e-4)
    assert np.abs(err).max() < 0.01


@pytest.mark.parametrize("fmt, payload, reason", [
    ("16UC1; compressedDepth rvl", struct.pack("<iff", 0, 0, 0) + b"\0" * 16, "unsupported_format"),
    ("16UC1; png compressed mono16", _encode_16uc1(np.ones((2, 2), np.uint16)), "unsupported_format"),
    ("8UC1; compressedDepth png", _encode_16uc1(np.ones((2, 2), np.uint16)), "depth_encoding"),
    ("32FC1; compressedDepth png", b"", "zero_size"),
    ("32FC1; compressedDepth png", struct.pack("<iff", 0, 1.0, 0.0), "corrupt_compressed"),
    ("16UC1; compressedDepth png", struct.pack("<iff", 0, 0, 0) + b"random bytes, no image", "corrupt_compressed"),
    ("16UC1; compressedDepth png", struct.pack("<iff", 0, 0, 0) + cv2.imencode(".jpg", np.zeros((8, 8), np.uint8))[1]
     .tobytes(), "unsupported_format"),
    ("16UC1; compressedDepth png", struct.pack("<iff", 0, 0, 0) + cv2.imencode(".png", np.full((4, 4), 9, np.uint8))[1]
     .tobytes(), "corrupt_compressed"),  # an 8-bit PNG is no depth
    ("32FC1; compressedDepth png", struct.pack("<iff", 0, float("nan"), 0.0) + _png16(np.ones((2, 2), np.uint16)),
     "corrupt_compressed"),
])
def test_bad_compressed_depth_is_refused_with_a_reason(fmt, payload, reason):
    assert _reason(lambda: decode_compressed_depth(fmt, payload)) == reason


def test_a_compressed_depth_bomb_is_refused_from_its_png_header(monkeypatch):
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", 20000, 20000, 16, 0, 0, 0, 0)
    bomb = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b"")
    monkeypatch.setattr(images.cv2, "imdecode", lambda *a, **k: pytest.fail("decoded"))
    assert _reason(lambda: decode_compressed_depth("16UC1; compressedDepth png",
                                                   struct.pack("<iff", 0, 0, 0) + bomb)) == "too_large"


def test_depth_messages_of_either_kind_give_the_same_depth():
    mm = np.array([[0, 1500], [2500, 40]], np.uint16)
    raw = SimpleNamespace(encoding="16UC1", width=2, height=2, step=4, is_bigendian=0, data=mm.tobytes())
    comp = SimpleNamespace(format="16UC1; compressedDepth png", data=_encode_16uc1(mm))
    a, b = depth_msg_to_depth(raw), depth_msg_to_depth(comp)
    np.testing.assert_array_equal(a.metres, b.metres)
    np.testing.assert_array_equal(a.valid, b.valid)
