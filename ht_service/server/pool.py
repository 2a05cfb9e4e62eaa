"""A bounded inference pool: model work runs in worker threads, never on the event loop.

ONNX Runtime releases the GIL while it runs, so a worker thread busy with a slow inference does
not stall health checks or other sessions' message handling. The queue is bounded: past
``max_queue`` waiting jobs new work is refused (HTTP 429 / WS ``busy``) instead of piling up
latency that no robot can use.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import heapq
import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from ht_service.server.metrics import Metrics

T = TypeVar("T")

__all__ = ["InferencePool", "PoolBusy", "PoolResult"]


class PoolBusy(RuntimeError):
    """The inference queue is full."""


@dataclass
class PoolResult:
    value: Any
    queue_s: float
    compute_s: float


class InferencePool:
    """Worker threads fed from two queues: chunk computations (``act``/``tick``, priority 0)
    always start before background work (frame encoding, priority 1), FIFO within each. With
    two or more workers, background jobs may occupy at most ``workers - 1`` of them, so one worker
    is always free for a robot's chunk: a chunk never waits behind a backlog of frame encodes."""

    def __init__(
        self, workers: int, max_queue: int, metrics: Metrics, debug_delay_s: float = 0.0
    ) -> None:
        self.workers = int(workers)
        self.max_queue = int(max_queue)
        self.metrics = metrics
        self.debug_delay_s = float(debug_delay_s)
        self._cv = threading.Condition()
        self._heap: list[tuple[int, int, Callable[[], None]]] = []
        self._background: collections.deque[Callable[[], None]] = collections.deque()
        self._bg_running = 0
        self._bg_limit = max(1, self.workers - 1)
        self._seq = itertools.count()
        self._closed = False
        self._in_flight = 0
        self._threads = [
            threading.Thread(target=self._worker, name=f"ht-infer-{i}", daemon=True)
            for i in range(self.workers)
        ]
        for t in self._threads:
            t.start()

    @property
    def in_flight(self) -> int:
        return self._in_flight

    def _next_job(self) -> tuple[Callable[[], None], bool] | None:
        if self._heap:
            return heapq.heappop(self._heap)[2], False
        if self._background and self._bg_running < self._bg_limit:
            self._bg_running += 1
            return self._background.popleft(), True
        return None

    def _worker(self) -> None:
        while True:
            with self._cv:
                picked = self._next_job()
                while picked is None and not self._closed:
                    self._cv.wait()
                    picked = self._next_job()
                if picked is None:
                    return
            job, background = picked
            try:
                job()
            finally:
                if background:
                    with self._cv:
                        self._bg_running -= 1
                        self._cv.notify_all()

    async def run(
        self, kind: str, fn: Callable[..., T], *args: Any, priority: int = 0
    ) -> PoolResult:
        """Run ``fn(*args)`` in a worker; returns its value with the queue and compute times.

        Raises :class:`PoolBusy` when more than ``workers + max_queue`` jobs are in flight.
        """
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        with self._cv:
            if self._closed:
                raise PoolBusy("the inference pool is shut down")
            if self._in_flight >= self.workers + self.max_queue:
                self.metrics.errors_total.labels(kind="busy").inc()
                raise PoolBusy(
                    f"inference queue is full ({self._in_flight} jobs in flight, "
                    f"limit {self.workers + self.max_queue})"
                )
            self._in_flight += 1
            self.metrics.queue_depth.set(self._in_flight)
        submitted = time.perf_counter()
        times = [0.0, 0.0]

        def settle(value: Any, exc: BaseException | None) -> None:
            if fut.cancelled():
                return
            if exc is not None:
                fut.set_exception(exc)
            else:
                fut.set_result(value)

        def job() -> None:
            start = time.perf_counter()
            times[0] = start - submitted
            value, error = None, None
            try:
                if fut.cancelled():  # the requester is gone: skip the work
                    return
                if self.debug_delay_s > 0:
                    time.sleep(self.debug_delay_s)
                value = fn(*args)
            except BaseException as exc:
                error = exc
            finally:
                times[1] = time.perf_counter() - start
                with self._cv:
                    self._in_flight -= 1
                    self.metrics.queue_depth.set(self._in_flight)
                with contextlib.suppress(RuntimeError):  # loop closed at shutdown
                    loop.call_soon_threadsafe(settle, value, error)

        with self._cv:
            if priority <= 0:
                heapq.heappush(self._heap, (int(priority), next(self._seq), job))
            else:
                self._background.append(job)
            self._cv.notify_all()
        value = await fut
        self.metrics.queue_seconds.labels(kind=kind).observe(times[0])
        self.metrics.compute_seconds.labels(kind=kind).observe(times[1])
        return PoolResult(value=value, queue_s=times[0], compute_s=times[1])

    def shutdown(self) -> None:
        with self._cv:
            self._closed = True
            self._heap.clear()
            self._background.clear()
            self._cv.notify_all()
