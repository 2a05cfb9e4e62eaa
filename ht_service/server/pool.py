"""A bounded inference pool: model work runs in worker threads, never on the event loop.

ONNX Runtime releases the GIL while it runs, so a worker thread busy with a slow inference does
not stall health checks or other sessions' message handling. The queue is bounded: past
``max_queue`` waiting jobs new work is refused (HTTP 429 / WS ``busy``) instead of piling up
latency that no robot can use.

Batched jobs (:meth:`InferencePool.run_batched`): callers of the same :class:`BatchSpec` (one
chunk, or one frame encode, per session) queue *items*; one job takes every item waiting (at
most ``max_items``) and runs them as one call, so several sessions share an encoder pass. A batch
waits for more items (at most ``wait_s``) only while the pool has nothing else to do and more
callers could contribute than it holds, so batching never idles a worker that has work, and a
lone session never waits (ht_service/server/batching.py builds the specs).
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

__all__ = ["BatchSpec", "InferencePool", "PoolBusy", "PoolResult"]


class PoolBusy(RuntimeError):
    """The inference queue is full."""


@dataclass
class PoolResult:
    value: Any
    queue_s: float
    compute_s: float
    batch: int = 1  # items in the batch this job ran in (1 for an unbatched job)


@dataclass(eq=False)
class BatchSpec:
    """How items of one kind are batched: ``fn(items, deliver)`` returns one value per item, in
    order (an exception instance fails only its own item; raising fails them all); it may hand
    an item's value over early with ``deliver(i, value)`` (its requester need not wait for the
    rest of the batch), and that item's place in the returned list is then ignored."""

    name: str  # the queue and the metrics label: "chunk" or "frames"
    fn: Callable[[list[Any], Callable[[int, Any], None]], list[Any]]
    max_items: int = 8
    wait_s: float = 0.0
    contributors: Callable[[], int] = lambda: 1  # how many callers could add an item now


@dataclass(eq=False)
class _Item:
    value: Any
    fut: asyncio.Future[Any]
    loop: asyncio.AbstractEventLoop
    submitted: float


@dataclass(eq=False)
class _BatchQueue:
    items: collections.deque[_Item]
    scheduled: bool = False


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
        self._batches: dict[str, _BatchQueue] = {}
        self._idle = 0  # workers waiting for a job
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
                    self._idle += 1
                    self._cv.wait()
                    self._idle -= 1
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
            self._admit()
        submitted = time.perf_counter()
        times = [0.0, 0.0]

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
                    loop.call_soon_threadsafe(_settle, fut, value, error)

        with self._cv:
            self._enqueue(priority, job)
        value = await fut
        self.metrics.queue_seconds.labels(kind=kind).observe(times[0])
        self.metrics.compute_seconds.labels(kind=kind).observe(times[1])
        return PoolResult(value=value, queue_s=times[0], compute_s=times[1])

    def _enqueue(self, priority: int, job: Callable[[], None]) -> None:
        """Queue ``job`` (the caller holds ``self._cv``)."""
        if priority <= 0:
            heapq.heappush(self._heap, (int(priority), next(self._seq), job))
        else:
            self._background.append(job)
        self._cv.notify_all()

    def _admit(self) -> None:
        """Count one more job in flight, or raise :class:`PoolBusy` (the caller holds the lock)."""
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

    async def run_batched(
        self, kind: str, spec: BatchSpec, item: Any, *, priority: int = 0
    ) -> PoolResult:
        """Queue ``item`` for ``spec``'s next batch; returns the item's value (queue time: to
        the batch's start; compute time: the whole batch's). Same queue bound as :meth:`run`."""
        loop = asyncio.get_running_loop()
        entry = _Item(item, loop.create_future(), loop, time.perf_counter())
        with self._cv:
            self._admit()
            q = self._batches.get(spec.name)
            if q is None:
                q = self._batches[spec.name] = _BatchQueue(collections.deque())
            q.items.append(entry)
            if not q.scheduled:
                q.scheduled = True
                self._enqueue(priority, lambda: self._run_batch(spec, q, priority))
            else:
                self._cv.notify_all()  # a batch waiting for items sees this one
        value, queue_s, compute_s, size = await entry.fut
        self.metrics.queue_seconds.labels(kind=kind).observe(queue_s)
        self.metrics.compute_seconds.labels(kind=kind).observe(compute_s)
        return PoolResult(value=value, queue_s=queue_s, compute_s=compute_s, batch=size)

    def _run_batch(self, spec: BatchSpec, q: _BatchQueue, priority: int) -> None:
        """A worker takes a batch of ``q``'s items (waiting a little for more, see the module
        docstring) and runs ``spec.fn`` once for them all. With idle workers beside it, the
        items are shared out instead (a batch is for a busy pool, not for idling workers)."""
        with self._cv:
            deadline = time.perf_counter() + spec.wait_s
            while (
                spec.wait_s > 0
                and self._idle == 0
                and len(q.items) < spec.max_items
                and len(q.items) < spec.contributors()
                and not self._heap
                and not self._background
                and not self._closed
            ):
                left = deadline - time.perf_counter()
                if left <= 0:
                    break
                self._cv.wait(left)
            helpers = self._idle  # idle workers that could take the rest at once
            if priority > 0:  # background: only as many as the background limit lets in
                helpers = min(helpers, max(0, self._bg_limit - self._bg_running))
            share = -(-len(q.items) // (1 + helpers))  # ceil: this worker's part
            taken = [q.items.popleft() for _ in range(min(spec.max_items, share))]
            if q.items:  # the rest go in the next batch
                self._enqueue(priority, lambda: self._run_batch(spec, q, priority))
            else:
                q.scheduled = False
        live = [e for e in taken if not e.fut.cancelled()]  # a requester gone: skip its work
        start = time.perf_counter()
        values: list[Any] = []
        error: BaseException | None = None
        delivered: set[int] = set()

        def hand_over(e: _Item, v: Any, compute_s: float) -> None:
            exc = v if isinstance(v, BaseException) else None
            out = None if exc is not None else (v, start - e.submitted, compute_s, len(live))
            with contextlib.suppress(RuntimeError):  # loop closed at shutdown
                e.loop.call_soon_threadsafe(_settle, e.fut, out, exc)

        def deliver(i: int, v: Any) -> None:
            if i not in delivered:
                delivered.add(i)
                hand_over(live[i], v, time.perf_counter() - start)

        try:
            if live:
                if self.debug_delay_s > 0:
                    time.sleep(self.debug_delay_s)
                values = list(spec.fn([e.value for e in live], deliver))
                if len(values) != len(live):
                    raise RuntimeError(f"batch {spec.name}: {len(values)} results for {len(live)}")
        except BaseException as exc:
            error = exc
        compute_s = time.perf_counter() - start
        with self._cv:
            self._in_flight -= len(taken)
            self.metrics.queue_depth.set(self._in_flight)
        if live:
            self.metrics.batch_size.labels(kind=spec.name).observe(len(live))
        for i, e in enumerate(live):
            if i not in delivered:
                hand_over(e, values[i] if error is None else error, compute_s)

    def shutdown(self) -> None:
        with self._cv:
            self._closed = True
            self._heap.clear()
            self._background.clear()
            self._batches.clear()
            self._cv.notify_all()


def _settle(fut: asyncio.Future[Any], value: Any, exc: BaseException | None) -> None:
    if fut.cancelled():
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(value)
