"""Input admission: time order, resizing, environment tagging, drops counted and warned once."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_ros.pipeline.admission import Admission
from airloop_ros.pipeline.pose_history import PoseHistory
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.ros.stats import Stats


class Log:
    def __init__(self):
        self.warnings = []

    def warning(self, msg):
        self.warnings.append(msg)


def make(queue_size=4, jump_s=10.0):
    log = Log()
    adm = Admission(DropOldestQueue(queue_size), PoseHistory(100, 0.1, 1.0, 1e-3, jump_s), Stats(), log,
                    (6, 8), "start", jump_s)
    return adm, log


def img(h=12, w=16):
    return np.full((h, w, 3), 100, np.uint8)


def test_frames_are_resized_and_tagged_with_the_environment_at_arrival():
    adm, _ = make()
    assert adm.submit_image(1_000, "cam", img())
    assert adm.begin_environment("b") == ("start", False)
    assert adm.begin_environment("b") == ("b", True)
    assert adm.submit_image(2_000, "cam", img())
    a, b = adm.frames.drain()
    assert a.rgb.shape == (6, 8, 3) and (a.env, b.env) == ("start", "b")
    assert (a.stamp_ns, a.frame_id) == (1_000, "cam")
    assert adm.stats.counts() == {"images": 2, "environment_switches": 1}
    adm.set_environment("loaded")  # a loaded state's environment: no switch counted
    assert adm.environment == "loaded" and adm.stats.counts()["environment_switches"] == 1
    with pytest.raises(ValueError, match="non-empty"):
        adm.begin_environment("  ")


def test_time_order_restart_and_full_queue_drops_are_counted_and_warned_once():
    adm, log = make(queue_size=2, jump_s=10.0)
    for s in (20, 20, 19):  # equal and older stamps: out of order
        adm.submit_image(s * 10**9, "cam", img())
    assert adm.submit_image(5 * 10**9, "cam", img())  # 15 s back: a restart (bag replayed)
    assert adm.stats.drops() == {"image_time_backwards": 2}
    assert sum("image_time_backwards" in w for w in log.warnings) == 1
    adm.submit_image(6 * 10**9, "cam", img())
    assert adm.stats.drops()["image_queue_full"] == 1  # 3 frames into 2 slots: the oldest went
    assert [f.stamp_ns // 10**9 for f in adm.frames.drain()] == [5, 6]


def test_odometry_rejections_are_counted_by_reason():
    adm, _ = make()
    pose = np.array([0, 0, 0, 0, 0, 0, 1.0])
    assert adm.submit_pose(10**9, pose)
    assert not adm.submit_pose(2 * 10**9, np.array([0, 0, 0, 0, 0, 0, 5.0]))  # not a unit quaternion
    assert not adm.submit_pose(3 * 10**9, np.full(7, np.nan))
    adm.reject_image("unknown_encoding", "yuv422")
    assert adm.stats.counts()["odom"] == 3 and adm.stats.counts()["images"] == 1
    drops = adm.stats.drops()
    assert drops["unknown_encoding"] == 1 and sum(drops.values()) == 3


def test_non_positive_stamps_are_refused_and_counted():
    adm, log = make()
    assert not adm.submit_image(0, "cam", img())
    assert not adm.submit_image(-5 * 10**9, "cam", img())
    assert not adm.submit_pose(0, np.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert not adm.submit_pose(-1, np.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert adm.stats.drops() == {"stamp_not_positive": 4} and len(adm.frames) == 0
    assert len(adm.history) == 0 and sum("stamp_not_positive" in w for w in log.warnings) == 1
    assert adm.submit_image(1, "cam", img()) and adm.submit_pose(1, np.array([0, 0, 0, 0, 0, 0, 1.0]))


def test_long_frame_ids_and_environment_names_are_refused_with_the_limit():
    from airloop_ros.pipeline.admission import InputRejected
    from airloop_ros.storage.database import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES
    adm, _ = make()
    assert not adm.submit_image(1_000, "c" * 100_000, img())
    assert not adm.submit_image(2_000, "é" * (MAX_FRAME_ID_BYTES // 2 + 1), img())  # counted in UTF-8 bytes
    assert adm.submit_image(3_000, "é" * (MAX_FRAME_ID_BYTES // 2), img())  # exactly the limit
    assert adm.stats.drops() == {"frame_id_too_long": 2}
    with pytest.raises(InputRejected, match=f"limit is {MAX_ENVIRONMENT_BYTES} bytes") as e:
        adm.begin_environment("x" * 1_000_000)
    assert e.value.reason == "environment_name_too_long" and adm.environment == "start"
    assert adm.begin_environment("y" * MAX_ENVIRONMENT_BYTES) == ("start", False)
    with pytest.raises(InputRejected):
        Admission(DropOldestQueue(1), PoseHistory(10, 0.1, 1.0, 1e-3, 0), Stats(), Log(), (6, 8), "z" * 129, 0)


def test_stamp_gaps_show_frames_the_transport_lost():
    adm, _ = make(queue_size=1000)
    t = 1.0
    for _ in range(30):  # 10 Hz, nothing lost
        t += 0.1
        adm.submit_image(round(t * 1e9), "cam", img())
    v = adm.stamp_view()
    assert v["gaps"] == 0 and v["missing"] == 0 and v["received_ratio"] > 0.95
    assert v["stamp_rate_hz"] == pytest.approx(10.0, rel=1e-3)
    for _ in range(30):  # the same camera, 9 of every 10 frames lost
        t += 1.0
        adm.submit_image(round(t * 1e9), "cam", img())
    v = adm.stamp_view()
    assert v["gaps"] == 30 and v["missing"] == 30 * 9 and v["received_ratio"] < 0.5
    assert v["stamp_rate_hz"] == pytest.approx(10.0, rel=1e-3)
    adm.submit_image(round((t - 50) * 1e9), "cam", img())  # a restart (bag replayed) is not a gap
    assert adm.stamp_view()["gaps"] == 30
