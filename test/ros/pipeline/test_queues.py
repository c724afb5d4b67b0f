"""Drop-oldest queue: bound, order, control items never dropped, wake-ups."""

from __future__ import annotations

import threading

import pytest

from airloop_ros.pipeline.queues import DropOldestQueue


def test_drops_oldest_droppable_and_keeps_order():
    q = DropOldestQueue(3)
    assert [q.put(i) for i in range(3)] == [None, None, None]
    assert q.put("env", droppable=False) is None  # control items do not count
    assert q.put(3) == 0  # full: the oldest frame goes
    assert q.put(4) == 1
    assert q.drain() == [2, "env", 3, 4]
    assert len(q) == 0


def test_control_items_survive_overflow():
    q = DropOldestQueue(1)
    q.put("ctl", droppable=False)
    q.put(1)
    assert q.put(2) == 1
    assert q.get(0) == "ctl" and q.get(0) == 2 and q.get(0) is None


def test_get_blocks_until_put_and_close_wakes():
    q = DropOldestQueue(2)
    got = []
    ready = threading.Event()

    def consumer():
        ready.set()
        got.append(q.get(timeout=10))
        got.append(q.get(timeout=10))

    t = threading.Thread(target=consumer)
    t.start()
    ready.wait(5)
    q.put("x")
    q.close()
    t.join(10)
    assert not t.is_alive()
    assert got == ["x", None]
    with pytest.raises(ValueError):
        DropOldestQueue(0)
