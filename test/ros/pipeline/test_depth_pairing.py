"""DepthPairing: depth images paired with colour stamps within a tolerance, bounded, unmatched counted."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from airloop_ros.pipeline.depth_pairing import DepthPairing

MS = 1_000_000


def depth(v: float) -> np.ndarray:
    return np.full((4, 5), v, np.float32)


@pytest.fixture
def drops():
    return []


def make(drops, capacity=4, tol_ms=10):
    return DepthPairing(capacity, tol_ms * MS, lambda reason, detail: drops.append((reason, detail)))


def test_nearest_depth_within_tolerance_is_taken_once(drops):
    p = make(drops)
    p.add(100 * MS, depth(1))
    p.add(108 * MS, depth(2))
    p.add(200 * MS, depth(3))
    assert p.take(105 * MS)[0, 0] == 2  # 3 ms beats 5 ms
    assert p.take(105 * MS)[0, 0] == 1  # the other one is still within 10 ms
    assert p.take(105 * MS) is None  # nothing left near 105 ms; the depth at 200 ms is too far
    assert p.take(200 * MS + 10 * MS)[0, 0] == 3  # exactly at the tolerance
    assert len(p) == 0 and drops == []


def test_no_depth_stream_returns_at_once_and_a_late_depth_is_waited_for(drops):
    p = make(drops)
    assert p.take(100 * MS, wait_s=1e6) is None  # no depth camera at all: never blocks
    p.add(50 * MS, depth(0))
    got = []
    ready = threading.Event()

    def taker():
        ready.set()
        got.append(p.take(100 * MS, wait_s=1e6))  # depth at 100 ms not here yet: waits for it
    t = threading.Thread(target=taker)
    t.start()
    ready.wait()
    p.add(101 * MS, depth(7))
    t.join(60)
    assert not t.is_alive() and got[0][0, 0] == 7
    # a depth newer than stamp + tolerance has arrived: the one wanted will not come, no waiting
    p.add(300 * MS, depth(9))
    assert p.take(200 * MS, wait_s=1e6) is None


def test_buffer_is_bounded_and_depth_without_colour_is_counted(drops):
    p = make(drops, capacity=3, tol_ms=5)
    p.note_image(10 * MS)
    for k in range(6):  # 10, 20, ... 60 ms; only 10 ms had a colour image
        p.add((k + 1) * 10 * MS, depth(k))
    assert len(p) == 3 and p.received == 6
    # 10 (matched: not counted), 20 and 30 ms left unmatched
    assert [r for r, _ in drops] == ["depth_unmatched", "depth_unmatched"]
    assert "0.020" in drops[0][1] and "0.030" in drops[1][1]


def test_bad_construction_is_refused(drops):
    with pytest.raises(ValueError, match="capacity"):
        make(drops, capacity=0)
    with pytest.raises(ValueError, match="tolerance"):
        DepthPairing(3, -1, lambda r, d: None)


def test_a_frame_that_is_no_keyframe_lets_its_depth_go(drops):
    p = make(drops, capacity=8)
    for i, v in enumerate((1, 2, 3)):
        p.note_image(100 * (i + 1) * MS)
        p.add(100 * (i + 1) * MS, depth(v))
    assert p.discard(205 * MS) == 1 and len(p) == 2  # the one within tolerance, no other
    assert p.take(200 * MS) is None and p.take(100 * MS)[0, 0] == 1 and p.take(300 * MS)[0, 0] == 3
    assert p.discard(500 * MS) == 0 and drops == []  # nothing there: nothing counted
    assert not p.evicted_near(200 * MS)  # discarded, not evicted for room


def test_evicted_stamps_are_remembered(drops):
    p = make(drops, capacity=2)
    for i in range(4):
        p.note_image(i * 100 * MS)
        p.add(i * 100 * MS, depth(i))
    assert p.evicted_near(0) and p.evicted_near(105 * MS) and not p.evicted_near(200 * MS)
    assert p.take(100 * MS) is None and p.take(300 * MS)[0, 0] == 3 and drops == []
