"""ServiceWorker: blocking service work runs off the executor thread, in order, bounded; the
node keeps taking images while a save waits for a stalled trainer."""

from __future__ import annotations

import threading

import pytest

from airloop_ros.testing import circle_route, drive, wait_for, wait_matched


@pytest.fixture
def bare(ros):
    """A plain node in the harness executor, its ServiceWorker, and a way to run coroutines there."""
    import rclpy.node

    from airloop_ros.ros.service_worker import ServiceWorker
    node = ros.add(rclpy.node.Node("service_worker_host", context=ros.context))
    worker = ServiceWorker(node, max_pending=2)
    yield node, worker, ros.executor
    worker.stop()


def test_results_and_exceptions_come_back_to_the_awaiting_coroutine(bare):
    _, worker, executor = bare
    caller = threading.get_ident()
    ran_on = []

    async def ok():
        return await worker.run(lambda: ran_on.append(threading.get_ident()) or 42)

    async def fails():
        try:
            await worker.run(lambda: 1 / 0)
        except ZeroDivisionError as exc:
            return f"raised {type(exc).__name__}"
        return "did not raise"

    t1, t2 = executor.create_task(ok), executor.create_task(fails)
    wait_for(lambda: t1.done() and t2.done(), 10, "both calls answered")
    assert t1.result() == 42 and t2.result() == "raised ZeroDivisionError"
    assert ran_on and ran_on[0] != caller


def test_calls_run_in_arrival_order_and_a_flood_is_refused_naming_the_bound(bare):
    _, worker, executor = bare
    gate, started, order = threading.Event(), threading.Event(), []

    def blocking(i):
        def fn():
            if i == 0:
                started.set()
                gate.wait(30)
            order.append(i)
            return i
        return fn

    async def call(i):
        try:
            return await worker.run(blocking(i))
        except RuntimeError as exc:
            return str(exc)

    first = executor.create_task(call, 0)
    wait_for(started.is_set, 10, "first call running")
    rest = []
    for i in (1, 2, 3):  # one at a time: the executor starts pending tasks newest first
        rest.append(executor.create_task(call, i))
        wait_for(lambda: worker.pending == min(i, 2) and (i < 3 or rest[-1].done()), 10, f"call {i} queued")
    assert rest[2].result() == "service busy: 2 calls already waiting"
    assert not first.done() and not rest[0].done()  # waiting behind the blocked call, not dropped
    gate.set()
    wait_for(lambda: first.done() and rest[0].done() and rest[1].done(), 10, "queued calls answered")
    assert [first.result(), rest[0].result(), rest[1].result()] == [0, 1, 2]
    assert order == [0, 1, 2]


def test_images_keep_flowing_while_save_state_waits_for_a_stalled_trainer(ros, tmp_path):
    from airloop_msgs.srv import SaveState
    gate, saving = threading.Event(), threading.Event()

    def hook(engine):
        save = engine.trainer.save

        def gated_save(path, include_memory):
            saving.set()
            gate.wait(60)
            return save(path, include_memory)
        engine.trainer.save = gated_save

    node = ros.airloop(engine_hook=hook, state_path=str(tmp_path / "state.ckpt"))
    probe = ros.probe()
    eng = node.engine
    wait_matched(node, probe)
    cli = probe.create_client(SaveState, "/airloop_node/save_state")
    try:
        wait_for(cli.service_is_ready, 20, "save_state service")
        fut = cli.call_async(SaveState.Request(path="", include_memory=False))
        wait_for(saving.is_set, 20, "save waiting on the trainer")
        # every image of a lap is taken by the node while the save is still pending
        drive(probe, eng, circle_route(8, 1.0, t0_s=100.0))
        assert not fut.done()
        gate.set()
        wait_for(fut.done, 30, "save_state response")
        assert fut.result().success, fut.result().message
        assert (tmp_path / "state.ckpt").exists()
    finally:
        gate.set()
        probe.destroy_client(cli)
