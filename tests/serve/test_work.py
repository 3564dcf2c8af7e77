"""The queue for model work (:class:`affcorrs.serve.work.ModelQueue`): one at a time in arrival
order, a bounded line, a time limit that leaves nobody holding the model, Retry-After."""

from __future__ import annotations

import threading
import time

import anyio
import pytest

from affcorrs.errors import BusyError
from affcorrs.serve.work import ModelQueue


def _wait_for(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _holder(q: ModelQueue, gate: threading.Event, inside: threading.Event) -> threading.Thread:
    def hold():
        with q.model():
            inside.set()
            assert gate.wait(30)

    t = threading.Thread(target=hold)
    t.start()
    assert inside.wait(10)
    return t


def test_model_is_held_one_at_a_time_in_arrival_order():
    q = ModelQueue(max_queue=3, timeout_s=30)
    gate, inside = threading.Event(), threading.Event()
    first = _holder(q, gate, inside)
    order: list[str] = []

    def take(name):
        with q.model():
            order.append(name)

    waiters = []
    for i, name in enumerate("BCD"):
        waiters.append(threading.Thread(target=take, args=(name,)))
        waiters[-1].start()
        _wait_for(lambda n=i + 1: q.waiting == n)  # in line before the next one comes
    assert order == []
    gate.set()
    for t in [first, *waiters]:
        t.join(10)
    assert order == ["B", "C", "D"] and q.waiting == 0


@pytest.mark.slow
def test_a_wait_past_the_time_limit_is_busy_and_leaves_nobody_holding_the_model():
    q = ModelQueue(max_queue=2, timeout_s=0.3)
    gate, inside = threading.Event(), threading.Event()
    holder = _holder(q, gate, inside)
    t0 = time.monotonic()
    with pytest.raises(BusyError) as e:
        with q.model():
            pytest.fail("must not get the model")
    assert 0.3 <= time.monotonic() - t0 < 5
    assert e.value.message == "the request waited 0.3 s for the model without starting"
    assert "--request-timeout" in e.value.hint and e.value.retry_after >= 1 and q.waiting == 0
    gate.set()
    holder.join(10)
    got = threading.Event()

    def take():
        with q.model():
            got.set()

    t = threading.Thread(target=take)
    t.start()
    assert got.wait(0.2), "the model is free again at once"  # far less than the time limit
    t.join(10)


def test_admission_refuses_at_once_beyond_the_line():
    q = ModelQueue(max_queue=1, timeout_s=30)
    gate = threading.Event()
    results: list[object] = []

    def work(tag):
        with q.model():
            assert gate.wait(30)
        return tag

    async def main():
        async with anyio.create_task_group() as tg:

            async def go(tag):
                results.append(await q.run(work, tag))

            tg.start_soon(go, "a")
            tg.start_soon(go, "b")
            while q.admitted < 2 or q.waiting < 1:
                await anyio.sleep(0.01)
            t0 = time.monotonic()
            with pytest.raises(BusyError) as e:
                await q.run(work, "c")
            assert time.monotonic() - t0 < 0.5 and q.admitted == 2
            assert e.value.message.startswith("the service is busy: 2 requests") and "--max-queue" in e.value.hint
            gate.set()
        assert q.admitted == 0

    anyio.run(main)
    assert sorted(results) == ["a", "b"]


class _Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_retry_after_is_the_median_model_time_times_the_requests_ahead():
    clock = _Clock()
    q = ModelQueue(max_queue=4, timeout_s=30, clock=clock)
    assert q.retry_after() == 1  # nothing known, nothing running
    for seconds in (2.0, 9.0, 4.0):
        with q.model():
            clock.now += seconds
    q.admitted = 3
    assert q.retry_after() == 12  # median 4 s x 3
    q.admitted = 0
    assert q.retry_after() == 4


def test_retry_after_before_any_pass_ended_uses_the_running_time():
    clock = _Clock()
    q = ModelQueue(max_queue=4, timeout_s=30, clock=clock)
    with q.model():
        clock.now = 2.5
        q.admitted = 2
        assert q.retry_after() == 5
    fast = ModelQueue(max_queue=4, timeout_s=30, clock=clock)
    with fast.model():
        clock.now += 0.01
    assert fast.retry_after() == 1  # at least 1
