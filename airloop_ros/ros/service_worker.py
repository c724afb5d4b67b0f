"""Blocking service work off the executor thread, awaited by ``async`` service callbacks.

The node spins in a SingleThreadedExecutor: rclpy's MultiThreadedExecutor rebuilds its wait
set in Python after every callback and busy-loops while a mutually exclusive group holds a ready
entity, which on a 2-core robot computer took most of a core away from the engine (see
``bench/bench_executor.py``). A single thread that only decodes and enqueues keeps up, but a
service that waits for the trainer (``save_state``, ``load_state``: up to ``wait_s``) must not
hold it. So a service callback is a coroutine that awaits :meth:`ServiceWorker.run`: the
blocking call runs on this part's one thread (services are served in arrival order), the
coroutine is suspended meanwhile and the executor keeps serving images and odometry; a guard
condition wakes the executor the moment the result is there, so the reply does not wait for the
next message.
"""

from __future__ import annotations

import queue
import threading
from typing import Any, Callable

from rclpy.task import Future

__all__ = ["ServiceWorker"]


class ServiceWorker:
    """One thread running blocking service calls in order; owns its queue and thread.

    ``max_pending`` bounds the calls waiting (a flood of requests is refused with
    ``RuntimeError`` naming the bound, not queued without end).
    """

    def __init__(self, node, max_pending: int = 8, name: str = "airloop-service"):
        self._wake = node.create_guard_condition(lambda: None)
        self._calls: queue.Queue = queue.Queue()
        self._max_pending = max_pending
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    @property
    def pending(self) -> int:
        """Calls queued behind the one running."""
        return self._calls.qsize()

    async def run(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` on the service thread; its result (or its exception, raised here)."""
        # only the executor thread calls run(): the size check and the put cannot race
        if self._calls.qsize() >= self._max_pending:
            raise RuntimeError(f"service busy: {self._max_pending} calls already waiting")
        done = Future()
        self._calls.put((fn, done))
        return await done

    def _loop(self) -> None:
        while True:
            item = self._calls.get()
            if item is None:
                return
            fn, done = item
            try:
                done.set_result(fn())
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting callback
                done.set_exception(exc)
            self._wake.trigger()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Finish the calls already queued, then end the thread."""
        self._calls.put(None)
        self._thread.join(timeout_s)
