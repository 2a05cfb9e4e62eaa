"""A bounded inference pool: model work runs in worker threads, never on the event loop.

ONNX Runtime releases the GIL while it runs, so a worker thread busy with a slow inference does
not stall health checks or other sessions' message handling. The queue is bounded: past
``max_queue`` waiting jobs new work is refused (HTTP 429 / WS ``busy``) instead of piling up
latency that no robot can use.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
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
    def __init__(
        self, workers: int, max_queue: int, metrics: Metrics, debug_delay_s: float = 0.0
    ) -> None:
        self.workers = int(workers)
        self.max_queue = int(max_queue)
        self.metrics = metrics
        self.debug_delay_s = float(debug_delay_s)
        self._executor = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="ht-infer")
        self._lock = threading.Lock()
        self._in_flight = 0

    @property
    def in_flight(self) -> int:
        return self._in_flight

    async def run(self, kind: str, fn: Callable[..., T], *args: Any) -> PoolResult:
        """Run ``fn(*args)`` in a worker; returns its value with the queue and compute times.

        Raises :class:`PoolBusy` when more than ``workers + max_queue`` jobs are in flight.
        """
        with self._lock:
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

        def job() -> T:
            start = time.perf_counter()
            times[0] = start - submitted
            try:
                if self.debug_delay_s > 0:
                    time.sleep(self.debug_delay_s)
                return fn(*args)
            finally:
                times[1] = time.perf_counter() - start

        try:
            loop = asyncio.get_running_loop()
            value = await loop.run_in_executor(self._executor, job)
        finally:
            with self._lock:
                self._in_flight -= 1
                self.metrics.queue_depth.set(self._in_flight)
        self.metrics.queue_seconds.labels(kind=kind).observe(times[0])
        self.metrics.compute_seconds.labels(kind=kind).observe(times[1])
        return PoolResult(value=value, queue_s=times[0], compute_s=times[1])

    def shutdown(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
