"""Seeded fuzz of the message conversion layer: random Image / CompressedImage / Odometry messages.

Every case either converts or is refused with the documented error type and a
reason from its table (ImageDecodeError / conversions.REASONS for images; the
admission's counted reasons for odometry and headers); any other exception
fails the test. Messages are real sensor_msgs / nav_msgs instances, so the
fields hold only what a DDS peer could send.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

sensor_msgs = pytest.importorskip("sensor_msgs.msg", reason="ROS 2 message packages are not importable")
from nav_msgs.msg import Odometry  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402

from airloop_core.images import ENCODINGS  # noqa: E402
from airloop_ros.pipeline.admission import Admission, InputRejected  # noqa: E402
from airloop_ros.pipeline.pose_history import REASONS as POSE_REASONS  # noqa: E402
from airloop_ros.pipeline.pose_history import PoseHistory
from airloop_ros.pipeline.queues import DropOldestQueue  # noqa: E402
from airloop_ros.ros.stats import Stats  # noqa: E402
from airloop_ros.ros.image_messages import REASONS, ImageDecodeError, compressed_msg_to_rgb, image_msg_to_rgb  # noqa: E402
from airloop_ros.ros.messages import pose_to_array, stamp_to_ns  # noqa: E402

CASES = 1500  # per message type
MAX_PIXELS = 4096 * 4096
ADMISSION_REASONS = set(InputRejected.REASONS) | set(POSE_REASONS) | {"image_time_backwards", "image_queue_full"}


def _admission() -> Admission:
    return Admission(DropOldestQueue(4), PoseHistory(100, 0.1, 1.0, 0.01, 5.0), Stats(),
                     logging.getLogger("fuzz"), (12, 16), "fuzz", 5.0)


def _stamp(rng, msg) -> None:
    msg.header.stamp.sec = int(rng.choice([rng.integers(-2**31, 2**31), rng.integers(-3, 5), 1_700_000_000]))
    msg.header.stamp.nanosec = int(rng.choice([rng.integers(0, 2**32), rng.integers(0, 10**9), 0]))
    kind = rng.integers(4)
    msg.header.frame_id = ["camera", "", "é" * int(rng.integers(0, 400)), "x" * int(rng.integers(0, 5000))][kind]


def _size(rng) -> int:
    return int(rng.choice([0, 1, rng.integers(1, 40), rng.integers(1, 70000), 2**32 - 1]))


def _random_image(rng) -> Image:
    m = Image()
    _stamp(rng, m)
    names = list(ENCODINGS) + ["RGB8", "bayer_rggb8", "32FC1", "", "\u00e9\u00e9", "x" * 300]
    plausible = rng.random() < 0.5  # a consistent message (then perhaps one field off), else anything
    m.encoding = str(list(ENCODINGS)[rng.integers(len(ENCODINGS))] if plausible else names[rng.integers(len(names))])
    m.height, m.width = ((int(rng.integers(1, 40)), int(rng.integers(1, 40))) if plausible
                         else (_size(rng), _size(rng)))
    ch, bpc = ENCODINGS.get(m.encoding.lower(), (3, 1))
    row = m.width * ch * bpc
    steps = [row, row + int(rng.integers(0, 9)), max(0, row - 1), int(rng.integers(0, 2**32))]
    m.step = int(min(2**32 - 1, steps[0] if plausible and rng.random() < 0.7 else steps[rng.integers(4)]))
    m.is_bigendian = int(rng.integers(2))
    need = m.step * m.height
    sizes = [need, need + 1, max(0, need - 1), int(rng.integers(0, 5000)), 0]
    n = sizes[0] if plausible and rng.random() < 0.7 else sizes[rng.integers(5)]
    m.data = rng.integers(0, 256, min(n, 200_000), dtype=np.uint8).tobytes()
    return m


def _valid_compressed(rng) -> bytes:
    h, w = int(rng.integers(1, 40)), int(rng.integers(1, 40))
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode([".png", ".jpg"][rng.integers(2)], img)
    assert ok
    return buf.tobytes()


def _random_compressed(rng) -> CompressedImage:
    m = CompressedImage()
    _stamp(rng, m)
    m.format = str(["jpeg", "png", "rgb8; jpeg compressed bgr8", "", "16UC1; compressedDepth", "tiff",
                    "bgr8; png compressed"][rng.integers(7)])
    data = bytearray(_valid_compressed(rng))
    how = rng.integers(6)
    if how == 1:  # truncated
        data = data[:int(rng.integers(0, len(data)))]
    elif how == 2:  # bytes flipped anywhere, header included
        for i in rng.integers(0, len(data), int(rng.integers(1, 20))):
            data[i] = int(rng.integers(256))
    elif how == 3 and data[:4] == b"\x89PNG":  # a declared size from nothing (a bomb's header)
        data[16:24] = int(rng.integers(0, 2**31)).to_bytes(4, "big") + int(rng.integers(0, 2**31)).to_bytes(4, "big")
    elif how == 4:  # noise
        data = bytearray(rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8).tobytes())
    elif how == 5:
        data = bytearray()
    m.data = bytes(data)
    return m


def _float(rng) -> float:
    return float(rng.choice([rng.normal(0, 10), np.nan, np.inf, -np.inf, 0.0, 1e308, -1e-300, rng.normal(0, 1e6)]))


def _random_odometry(rng) -> Odometry:
    m = Odometry()
    _stamp(rng, m)
    p, q = m.pose.pose.position, m.pose.pose.orientation
    p.x, p.y, p.z = _float(rng), _float(rng), _float(rng)
    if rng.random() < 0.5:  # a unit quaternion, perhaps slightly off
        v = rng.normal(size=4)
        v = v / np.linalg.norm(v) * (1 + float(rng.choice([0.0, 1e-4, 0.02, -0.5])))
        q.x, q.y, q.z, q.w = (float(x) for x in v)
    else:
        q.x, q.y, q.z, q.w = _float(rng), _float(rng), _float(rng), _float(rng)
    return m


@pytest.mark.parametrize("kind", ["image", "compressed"])
def test_image_messages_convert_or_are_refused_with_a_reason(kind):
    rng = np.random.default_rng(12 if kind == "image" else 13)
    make, convert = ((_random_image, image_msg_to_rgb) if kind == "image"
                     else (_random_compressed, compressed_msg_to_rgb))
    adm = _admission()
    converted, reasons = 0, {}
    for case in range(CASES):
        msg = make(rng)
        try:
            rgb = convert(msg, MAX_PIXELS)
        except ImageDecodeError as exc:
            assert exc.reason in REASONS and str(exc).startswith(exc.reason), (case, exc)
            reasons[exc.reason] = reasons.get(exc.reason, 0) + 1
            continue
        assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3, case
        converted += 1
        adm.submit_image(stamp_to_ns(msg.header.stamp), msg.header.frame_id, rgb)  # never raises
    # the generator reaches both outcomes and several reasons (else it tests little)
    assert converted > 50 and len(reasons) >= 4, (converted, reasons)
    assert set(adm.stats.drops()) <= ADMISSION_REASONS, adm.stats.drops()


def test_odometry_messages_are_taken_or_counted_with_a_reason():
    rng = np.random.default_rng(14)
    adm = _admission()
    taken = 0
    for _ in range(CASES):
        msg = _random_odometry(rng)
        taken += adm.submit_pose(stamp_to_ns(msg.header.stamp), pose_to_array(msg.pose.pose))
    drops = adm.stats.drops()
    assert set(drops) <= ADMISSION_REASONS, drops
    assert taken + sum(drops.values()) == CASES and taken > 20 and len(drops) >= 3, (taken, drops)
