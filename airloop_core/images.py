"""Decode camera payloads (raw, PNG/JPEG compressed, depth) into arrays, or reject them with a reason.

The one decoder of the project: the node (``airloop_ros.ros.image_messages``) and the
bag tools (``bags_tools.typestore``) both call it. It is ROS-free: callers pass
the fields of a ``sensor_msgs/Image`` (encoding, width, height, step,
is_bigendian, data) or of a ``sensor_msgs/CompressedImage`` (format, data).

Raw colour encodings besides the RGB/BGR(A) and grey ones (names as in
sensor_msgs/image_encodings.hpp): ``8UC3`` is taken as bgr8 (what cv_bridge
assumes); ``uyvy``/``yuv422`` and ``yuyv``/``yuv422_yuy2`` (packed YUV 4:2:2),
``nv12``/``nv21`` (a Y plane of ``height`` rows, then ``height / 2`` rows of
interleaved chroma, both ``step`` bytes apart) are BT.601 video range, converted
by OpenCV as cv_bridge does; ``bayer_rggb8``/``bggr8``/``gbrg8``/``grbg8`` name the
2x2 pattern from the top-left pixel and are demosaiced by OpenCV, whose Bayer codes
name the pattern one pixel down and right (``bayer_rggb8`` is ``COLOR_BayerBG2RGB``).

Depth also comes as image_transport's ``compressedDepth`` (:func:`decode_compressed_depth`).

Every rejection is an :class:`ImageDecodeError` whose ``reason`` is a key of
:data:`REASONS` (the node counts drops per reason). Nothing is allocated in
proportion to a size the payload only *claims*: raw sizes are checked against
``max_pixels`` before the data is touched, and a compressed PNG/JPEG has its
declared size read from its header (PNG IHDR, JPEG SOF) before it is decoded,
so a small file declaring a huge image (a decompression bomb) never reaches
``cv2.imdecode``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from .rejection import ReasonError

__all__ = [
    "resize_rgb",
    "DEFAULT_MAX_PIXELS",
    "DEPTH_ENCODINGS",
    "ENCODINGS",
    "REASONS",
    "DepthImage",
    "ImageDecodeError",
    "compressed_size",
    "decode_compressed",
    "decode_compressed_depth",
    "decode_depth",
    "decode_raw",
]

# reason code -> what it means (also the diagnostics key suffix).
REASONS = {
    "unknown_encoding": "Image.encoding is not one this decoder handles",
    "zero_size": "height, width or data length is zero",
    "too_large": "height * width (declared, or read from a compressed header) exceeds the maximum",
    "step_mismatch": "Image.step is smaller than one row of pixels",
    "odd_size": "a chroma-subsampled encoding needs an even width (YUV 4:2:2) or an even width and height (NV12/NV21)",
    "truncated": "data is shorter than step * height",
    "size_mismatch": "data is longer than step * height",
    "unsupported_format": "CompressedImage.format or payload is not PNG or JPEG (compressedDepth: not PNG)",
    "corrupt_compressed": "the compressed payload's header or data did not decode",
    "depth_encoding": "a depth image is not 32FC1 (metres) or 16UC1 (millimetres)",
}

# encoding (lower case) -> (channels, bytes per channel) of one row's pixels; 8UC1/16UC1 are the
# generic aliases cameras publish for mono8/mono16, 8UC3 for bgr8. A YUV 4:2:2 pixel is two bytes
# (luma and one of the pair's chroma); NV12/NV21 rows are the Y plane's, their chroma rows follow.
ENCODINGS = {
    "mono8": (1, 1),
    "8uc1": (1, 1),
    "mono16": (1, 2),
    "16uc1": (1, 2),
    "rgb8": (3, 1),
    "bgr8": (3, 1),
    "8uc3": (3, 1),
    "rgba8": (4, 1),
    "bgra8": (4, 1),
    "uyvy": (2, 1),
    "yuv422": (2, 1),
    "yuyv": (2, 1),
    "yuv422_yuy2": (2, 1),
    "nv12": (1, 1),
    "nv21": (1, 1),
    "bayer_rggb8": (1, 1),
    "bayer_bggr8": (1, 1),
    "bayer_gbrg8": (1, 1),
    "bayer_grbg8": (1, 1),
}

# encoding -> the OpenCV conversion to RGB of the encodings OpenCV converts.
_CV_TO_RGB = {
    "uyvy": cv2.COLOR_YUV2RGB_UYVY,
    "yuv422": cv2.COLOR_YUV2RGB_UYVY,
    "yuyv": cv2.COLOR_YUV2RGB_YUYV,
    "yuv422_yuy2": cv2.COLOR_YUV2RGB_YUYV,
    "nv12": cv2.COLOR_YUV2RGB_NV12,
    "nv21": cv2.COLOR_YUV2RGB_NV21,
    # OpenCV names the pattern of the 2x2 block starting at the second row and column
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
_YUV422 = ("uyvy", "yuv422", "yuyv", "yuv422_yuy2")
_NV = ("nv12", "nv21")

# depth encoding (as REP 118 / image_encodings name them) -> (numpy dtype char, metres per unit).
DEPTH_ENCODINGS = {"32FC1": ("f4", 1.0), "16UC1": ("u2", 0.001)}

# Enough for an 8K frame; bounds the memory one message can make us allocate.
DEFAULT_MAX_PIXELS = 8192 * 8192

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic ...):
# C0-CF except C4 (DHT), C8 (JPG extension) and CC (DAC).
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field.
_JPEG_STANDALONE = frozenset(range(0xD0, 0xD8)) | {0x01}


class ImageDecodeError(ReasonError):
    """A payload that cannot be turned into an image; ``reason`` is a key of REASONS."""

    REASONS = REASONS


@dataclass(frozen=True)
class DepthImage:
    """Depth in metres, float32 (H, W), and where it is a measurement.

    ``valid`` is False where the value is NaN/inf, zero (no return, the 16UC1
    convention) or negative; those pixels keep their decoded value in ``metres``.
    """

    metres: np.ndarray
    valid: np.ndarray


def _as_bytes(data) -> memoryview:
    # rclpy gives array('B') or bytes; rosbags and callers give numpy arrays.
    if isinstance(data, np.ndarray):
        return memoryview(np.ascontiguousarray(data, dtype=np.uint8).reshape(-1))
    return memoryview(data).cast("B")


def _rows(height, width, step, data, bytes_per_pixel: int, encoding, max_pixels: int,
          rows_per_height: float = 1.0) -> np.ndarray:
    """(rows, width * bytes_per_pixel) uint8 view of the pixel bytes, after every size check.

    ``rows = height * rows_per_height`` (1.5 for NV12/NV21, whose chroma rows follow the luma).
    """
    height, width, step = int(height), int(width), int(step)
    buf = _as_bytes(data)
    if height <= 0 or width <= 0 or len(buf) == 0:
        raise ImageDecodeError("zero_size", f"height={height} width={width} len(data)={len(buf)}")
    if height * width > max_pixels:
        raise ImageDecodeError("too_large", f"{height}x{width} > max_pixels={max_pixels}")
    row = width * bytes_per_pixel
    if step < row:
        raise ImageDecodeError("step_mismatch", f"step={step} < width*bytes per pixel={row} ({encoding})")
    n_rows = int(height * rows_per_height)
    need = step * n_rows
    what = "step*height" if rows_per_height == 1.0 else f"step*height*{rows_per_height:g}"
    if len(buf) < need:
        raise ImageDecodeError("truncated", f"len(data)={len(buf)} < {what}={need}")
    if len(buf) > need:
        raise ImageDecodeError("size_mismatch", f"len(data)={len(buf)} > {what}={need}")
    return np.frombuffer(buf, dtype=np.uint8).reshape(n_rows, step)[:, :row]


def decode_raw(encoding: str, width: int, height: int, step: int, is_bigendian, data, *,
               max_pixels: int = DEFAULT_MAX_PIXELS, keep_mono: bool = False) -> np.ndarray:
    """RGB uint8 ``(height, width, 3)`` of a raw ``sensor_msgs/Image`` payload.

    Rows are ``step`` bytes apart (padding after the pixels is ignored);
    ``len(data)`` must equal ``step * height`` exactly (``step * height * 3 / 2``
    for NV12/NV21). 16-bit grey maps to 8 bit
    by ``round(v16 / 257)`` (full range to full range), honouring
    ``is_bigendian``. Grey is replicated to three channels unless ``keep_mono``
    (then ``(height, width)``); alpha is dropped. YUV and Bayer encodings
    become RGB (module doc). The result never aliases ``data``.
    """
    enc = str(encoding).strip().lower()
    if enc not in ENCODINGS:
        raise ImageDecodeError("unknown_encoding", f"encoding {encoding!r} (supported: {sorted(ENCODINGS)})")
    channels, depth = ENCODINGS[enc]
    if (enc in _YUV422 or enc in _NV) and int(width) % 2:
        raise ImageDecodeError("odd_size", f"{encoding} of odd width {width}")
    if enc in _NV and int(height) % 2:
        raise ImageDecodeError("odd_size", f"{encoding} of odd height {height}")
    rows = _rows(height, width, step, data, channels * depth, encoding, max_pixels, 1.5 if enc in _NV else 1.0)
    h, w = int(height), int(width)
    if enc in _CV_TO_RGB:
        # (h, w, 2) for packed YUV, (1.5 h, w) for NV12/NV21, (h, w) for a mosaic
        src = np.ascontiguousarray(rows).reshape(h, w, 2) if enc in _YUV422 else np.ascontiguousarray(rows)
        return cv2.cvtColor(src, _CV_TO_RGB[enc])
    if depth == 2:
        px16 = np.ascontiguousarray(rows).view(">u2" if is_bigendian else "<u2").reshape(h, w)
        # (v + 128) // 257 == round(v / 257) for integers in [0, 65535].
        grey = ((px16.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif channels == 1:
        grey = rows.reshape(h, w)
    else:
        px = rows.reshape(h, w, channels)
        if enc in ("rgb8", "rgba8"):
            return px[:, :, :3].copy()
        return px[:, :, 2::-1].copy()  # bgr8/bgra8/8UC3 -> rgb
    return grey.copy() if keep_mono else np.repeat(grey[:, :, None], 3, axis=2)


def _png_size(buf: memoryview) -> tuple[int, int]:
    # The IHDR chunk must come first: length (4) 'IHDR' width (4) height (4), big endian.
    if len(buf) < 24 or bytes(buf[12:16]) != b"IHDR":
        raise ImageDecodeError("corrupt_compressed", "PNG without an IHDR header chunk")
    width, height = struct.unpack(">II", buf[16:24])
    return height, width


def _jpeg_size(buf: memoryview) -> tuple[int, int]:
    pos, n = 2, len(buf)
    while pos + 4 <= n:
        if buf[pos] != 0xFF:
            raise ImageDecodeError("corrupt_compressed", f"JPEG marker expected at byte {pos}")
        marker = buf[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker in _JPEG_STANDALONE:
            pos += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            break
        (length,) = struct.unpack(">H", buf[pos + 2:pos + 4])
        if length < 2:
            raise ImageDecodeError("corrupt_compressed", f"JPEG segment length {length} at byte {pos}")
        if marker in _JPEG_SOF:
            if pos + 9 > n:
                break
            height, width = struct.unpack(">HH", buf[pos + 5:pos + 9])
            if height == 0:  # height defined later by a DNL marker: size unknown up front
                raise ImageDecodeError("unsupported_format", "JPEG whose height is only given after the scan (DNL)")
            return height, width
        pos += 2 + length
    raise ImageDecodeError("corrupt_compressed", "JPEG without a frame header (SOF) before its scan data")


def compressed_size(data) -> tuple[str, int, int]:
    """``(codec, height, width)`` a PNG/JPEG payload declares in its header; nothing is decoded."""
    buf = _as_bytes(data)
    if len(buf) == 0:
        raise ImageDecodeError("zero_size", "CompressedImage.data is empty")
    if bytes(buf[:8]) == _PNG_SIGNATURE:
        return ("png", *_png_size(buf))
    if bytes(buf[:2]) == b"\xff\xd8":
        return ("jpeg", *_jpeg_size(buf))
    raise ImageDecodeError("corrupt_compressed", f"{len(buf)} bytes that are neither PNG nor JPEG")


def decode_compressed(fmt: str, data, *, max_pixels: int = DEFAULT_MAX_PIXELS,
                      keep_mono: bool = False) -> np.ndarray:
    """RGB uint8 ``(H, W, 3)`` of a ``sensor_msgs/CompressedImage`` PNG or JPEG payload.

    ``fmt`` follows image_transport (``"jpeg"``, ``"png"``,
    ``"<enc>; <codec> compressed <enc>"``); the codec is taken from the payload's
    own signature. ``compressedDepth`` payloads are refused (not camera images).
    With ``keep_mono`` a format starting with ``mono8`` decodes to ``(H, W)``.
    """
    text = str(fmt).strip().lower()
    if "compresseddepth" in text:
        raise ImageDecodeError("unsupported_format", f"format {fmt!r} is a depth payload")
    codec, height, width = compressed_size(data)  # raises before anything is decoded
    if height <= 0 or width <= 0:
        raise ImageDecodeError("zero_size", f"{codec} header declares {height}x{width}")
    if height * width > max_pixels:
        raise ImageDecodeError("too_large", f"{codec} header declares {height}x{width} > max_pixels={max_pixels}")
    mono = keep_mono and text.startswith("mono8")
    buf = np.frombuffer(_as_bytes(data), dtype=np.uint8)
    try:
        # EXIF orientation ignored: the header's size is the size we checked.
        flags = (cv2.IMREAD_GRAYSCALE if mono else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
        img = cv2.imdecode(buf, flags)
    except cv2.error as exc:  # cv2 raises on some malformed payloads instead of returning None
        raise ImageDecodeError("corrupt_compressed", f"cv2.imdecode failed: {exc}") from None
    if img is None or img.size == 0 or img.shape[:2] != (height, width):
        got = None if img is None else img.shape
        raise ImageDecodeError("corrupt_compressed",
                               f"{buf.size} bytes of {codec} ({height}x{width} declared) decoded to {got}")
    return img if mono else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_depth(encoding: str, width: int, height: int, step: int, is_bigendian, data, *,
                 max_pixels: int = DEFAULT_MAX_PIXELS) -> DepthImage:
    """Metres (float32 ``(height, width)``) and validity mask of a depth ``sensor_msgs/Image``.

    ``32FC1`` is metres, ``16UC1`` millimetres (REP 118); ``is_bigendian`` is honoured.
    """
    enc = str(encoding).strip()
    if enc not in DEPTH_ENCODINGS:
        raise ImageDecodeError("depth_encoding", f"encoding {encoding!r} (supported: {sorted(DEPTH_ENCODINGS)})")
    kind, scale = DEPTH_ENCODINGS[enc]
    dt = np.dtype((">" if is_bigendian else "<") + kind)
    rows = _rows(height, width, step, data, dt.itemsize, encoding, max_pixels)
    values = np.ascontiguousarray(rows).view(dt).reshape(rows.shape[0], int(width))
    metres = values.astype(np.float32)
    if scale != 1.0:
        metres *= np.float32(scale)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(metres) & (metres > 0)
    return DepthImage(metres=metres, valid=valid)


# image_transport's compressedDepth ConfigHeader: int32 format (0 = inverse depth), float32 depthQuantA,
# float32 depthQuantB, in the publisher's byte order (little endian on every platform ROS 2 ships for).
_DEPTH_HEADER = struct.Struct("<iff")


def decode_compressed_depth(fmt: str, data, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> DepthImage:
    """Metres and validity mask of an image_transport ``compressedDepth`` ``sensor_msgs/CompressedImage``.

    ``fmt`` is ``"<encoding>; compressedDepth png"`` (older publishers: ``"<encoding>; compressedDepth"``,
    or the encoding alone); ``data`` is a 12-byte header (format, depthQuantA, depthQuantB) and a
    16-bit PNG. For ``16UC1`` the PNG holds the millimetres themselves; for ``32FC1`` quantised inverse
    depth ``v``, with ``depth = depthQuantA / (v - depthQuantB)`` and 0 meaning no depth. The RVL codec
    is refused (``unsupported_format``); the PNG's size is checked from its header first.
    """
    text = str(fmt).strip()
    encoding, _, codec = text.partition(";")
    encoding, codec = encoding.strip(), codec.strip().lower()
    if encoding not in DEPTH_ENCODINGS:
        raise ImageDecodeError("depth_encoding", f"compressedDepth format {fmt!r}: encoding {encoding!r} "
                                                 f"(supported: {sorted(DEPTH_ENCODINGS)})")
    if codec not in ("", "compresseddepth", "compresseddepth png"):
        raise ImageDecodeError("unsupported_format", f"compressedDepth format {fmt!r} (only png is decoded)")
    buf = _as_bytes(data)
    if len(buf) == 0:
        raise ImageDecodeError("zero_size", "CompressedImage.data is empty")
    if len(buf) <= _DEPTH_HEADER.size:
        raise ImageDecodeError("corrupt_compressed", f"{len(buf)} bytes: no PNG after the "
                                                     f"{_DEPTH_HEADER.size}-byte compressedDepth header")
    _, quant_a, quant_b = _DEPTH_HEADER.unpack(buf[:_DEPTH_HEADER.size])
    png = buf[_DEPTH_HEADER.size:]
    codec_name, height, width = compressed_size(png)  # raises before anything is decoded
    if codec_name != "png":
        raise ImageDecodeError("unsupported_format", f"compressedDepth payload is {codec_name}, not PNG")
    if height <= 0 or width <= 0:
        raise ImageDecodeError("zero_size", f"png header declares {height}x{width}")
    if height * width > max_pixels:
        raise ImageDecodeError("too_large", f"png header declares {height}x{width} > max_pixels={max_pixels}")
    try:
        values = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise ImageDecodeError("corrupt_compressed", f"cv2.imdecode failed: {exc}") from None
    if values is None or values.shape != (height, width) or values.dtype != np.uint16:
        got = None if values is None else f"{values.dtype} {values.shape}"
        raise ImageDecodeError("corrupt_compressed", f"compressedDepth PNG ({height}x{width} declared) decoded to "
                                                     f"{got}, not 16-bit grey")
    if encoding == "16UC1":
        metres = values.astype(np.float32) * np.float32(DEPTH_ENCODINGS["16UC1"][1])
    else:
        if not (np.isfinite(quant_a) and np.isfinite(quant_b)):
            raise ImageDecodeError("corrupt_compressed", f"compressedDepth quantisation ({quant_a}, {quant_b}) "
                                                         f"is not finite")
        with np.errstate(divide="ignore", invalid="ignore"):
            metres = (np.float32(quant_a) / (values.astype(np.float32) - np.float32(quant_b))).astype(np.float32)
        metres[values == 0] = np.nan
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(metres) & (metres > 0)
    return DepthImage(metres=metres, valid=valid)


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
