"""The service's queue for model work: one model pass at a time, in arrival order, at most
``max_queue`` requests waiting, none waiting longer than ``timeout_s``.

A request for model work (a transfer, a retrieval) is *admitted* on the event loop before it
takes a thread (:meth:`ModelQueue.run`): with one running and ``max_queue`` admitted beside it,
the next gets :class:`~affcorrs.errors.BusyError` at once (the service's 503 with
``Retry-After``). Admitted work runs in worker threads of the queue's own
:class:`anyio.CapacityLimiter`, so it never holds the threads that the service's reads
(``/v1/supports``, thumbnails, ``/v1/backbones``) run in, and reads never take the model.
Inside its thread the work holds the model with :meth:`ModelQueue.model` for its passes:
first come, first served; a request that cannot start within ``timeout_s`` gets BusyError
and leaves the line (it never holds the model).
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial
from typing import TypeVar

import anyio
import anyio.to_thread

from ..errors import BusyError

__all__ = ["ModelQueue"]

T = TypeVar("T")

#: how many recent model times the Retry-After estimate takes the median of
HISTORY = 32


class _Waiter:
    """One request in line for the model; ``granted`` once the model is handed to it."""

    __slots__ = ("granted",)

    def __init__(self) -> None:
        self.granted = False


class ModelQueue:
    """One model, requests for it in a bounded line.

    Args:
        max_queue: requests admitted beyond the one running (0: none wait).
        timeout_s: the longest wait for the model (seconds).
        clock: monotonic seconds (tests give a fake one to time the passes).

    Attributes:
        admitted: requests admitted and not finished (running, waiting, or decoding their
            inputs before they wait); read and written on the event loop only.
    """

    def __init__(self, max_queue: int, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.max_queue, self.timeout_s = int(max_queue), float(timeout_s)
        self._clock = clock
        self.admitted = 0
        self.limiter = anyio.CapacityLimiter(self.max_queue + 1)  # never the bottleneck: admission is
        self._cond = threading.Condition()
        self._held_since: float | None = None  # monotonic start of the running pass; None: free
        self._line: deque[_Waiter] = deque()
        self._times: deque[float] = deque(maxlen=HISTORY)

    @property
    def waiting(self) -> int:
        """Requests in line for the model now."""
        with self._cond:
            return len(self._line)

    def retry_after(self) -> int:
        """An estimate of the seconds until a request taken now would start: the median of
        the recent model times (or, before the first one ends, the running one's time so far)
        times the requests ahead of it; at least 1."""
        with self._cond:
            times = list(self._times)
            since = self._held_since
        per = statistics.median(times) if times else (self._clock() - since if since is not None else 1.0)
        return max(1, math.ceil(per * max(1, self.admitted)))

    async def run(self, fn: Callable[..., T], *args: object) -> T:
        """``fn(*args)`` in a worker thread of the queue (it takes the model with :meth:`model`).

        Raises:
            BusyError: one running and ``max_queue`` admitted already (nothing is decoded).
        """
        if self.admitted > self.max_queue:
            raise BusyError(
                f"the service is busy: {self.admitted} requests wait for the model or run "
                f"(at most {self.max_queue} wait beside the running one)",
                "retry after the Retry-After seconds (the server's --max-queue sets the line's length)",
                retry_after=self.retry_after(),
            )
        self.admitted += 1
        try:
            return await anyio.to_thread.run_sync(partial(fn, *args), limiter=self.limiter)
        finally:
            self.admitted -= 1

    @contextmanager
    def model(self) -> Iterator[None]:
        """Hold the model (in a worker thread): wait in line at most ``timeout_s``.

        Raises:
            BusyError: the model was not free within ``timeout_s`` (the request leaves the line).
        """
        self._acquire()
        t0 = self._clock()
        try:
            yield
        finally:
            with self._cond:
                self._times.append(self._clock() - t0)
            self._release()

    def _acquire(self) -> None:
        with self._cond:
            if self._held_since is None and not self._line:
                self._held_since = self._clock()
                return
            me = _Waiter()
            self._line.append(me)
            deadline = self._clock() + self.timeout_s
            while not me.granted:
                left = deadline - self._clock()
                if left <= 0:
                    self._line.remove(me)
                    break
                self._cond.wait(left)
            if me.granted:  # handed over by _release, which set _held_since
                return
        raise BusyError(
            f"the request waited {self.timeout_s:g} s for the model without starting",
            "retry after the Retry-After seconds (the server's --request-timeout sets the wait)",
            retry_after=self.retry_after(),
        )

    def _release(self) -> None:
        with self._cond:
            if self._line:
                self._line.popleft().granted = True  # first come, first served
                self._held_since = self._clock()
                self._cond.notify_all()
            else:
                self._held_since = None
