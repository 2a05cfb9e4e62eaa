"""Prometheus metrics, one registry per app (so several apps in one process do not clash)."""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

__all__ = ["Metrics"]

# Latency buckets around the 66.7 ms control budget (seconds).
_BUCKETS = (
    0.001,
    0.0025,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.04,
    0.05,
    0.0667,
    0.1,
    0.15,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
)


class Metrics:
    """Request, queue and compute histograms, sessions gauge, error counters."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.request_seconds = Histogram(
            "ht_request_seconds",
            "Request handling time (HTTP request or WS act/tick, received to reply sent)",
            ["endpoint"],
            buckets=_BUCKETS,
            registry=r,
        )
        self.queue_seconds = Histogram(
            "ht_queue_seconds",
            "Time an inference job waited for a worker",
            ["kind"],
            buckets=_BUCKETS,
            registry=r,
        )
        self.compute_seconds = Histogram(
            "ht_compute_seconds",
            "Time an inference job ran in its worker",
            ["kind"],
            buckets=_BUCKETS,
            registry=r,
        )
        self.sessions = Gauge("ht_sessions", "Open WebSocket streaming sessions", registry=r)
        self.keep_warm_threads = Gauge(
            "ht_keep_warm_threads", "Idle-priority keep-warm spinner threads running", registry=r
        )
        self.requests_total = Counter(
            "ht_requests_total", "HTTP requests", ["endpoint", "status"], registry=r
        )
        self.errors_total = Counter("ht_errors_total", "Errors by kind", ["kind"], registry=r)
        self.ws_messages_total = Counter(
            "ht_ws_messages_total", "WebSocket messages received", ["type"], registry=r
        )
        self.frames_encoded_total = Counter(
            "ht_frames_encoded_total", "Frames run through the vision encoder", registry=r
        )
        self.frames_cache_hits_total = Counter(
            "ht_frames_cache_hits_total",
            "Frame embeddings an observation found already cached",
            registry=r,
        )
        self.frames_skipped_total = Counter(
            "ht_frames_skipped_total",
            "Frames that left a session's buffer never encoded: no chunk selected them",
            registry=r,
        )
        self.encoder_calls_total = Counter(
            "ht_encoder_calls_total",
            "Encoder runs (ONNX Runtime calls), by encoder (vision, audio)",
            ["encoder"],
            registry=r,
        )
        self.encoder_rows_total = Counter(
            "ht_encoder_rows_total",
            "Rows through the encoders (frames, audio windows), by encoder",
            ["encoder"],
            registry=r,
        )
        self.encoder_batched_calls_total = Counter(
            "ht_encoder_batched_calls_total",
            "Encoder runs that held rows of more than one session (cross-session batching)",
            ["encoder"],
            registry=r,
        )
        self.batch_size = Histogram(
            "ht_batch_size",
            "Items (sessions' chunks or frame encodes) per batched pool job, by kind",
            ["kind"],
            buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32, 64),
            registry=r,
        )
        self.queue_depth = Gauge(
            "ht_queue_depth", "Inference jobs submitted and not yet finished", registry=r
        )
        self.pending = Gauge(
            "ht_pending_connections",
            "WebSockets open and waiting for their hello (not sessions yet)",
            registry=r,
        )
        self.refused_total = Counter(
            "ht_sessions_refused_total",
            "WebSocket sessions refused or closed before they began, by reason "
            "(capacity, max_sessions, pending_evicted)",
            ["reason"],
            registry=r,
        )
        self.capacity_budget = Gauge(
            "ht_capacity_worker_seconds",
            "Compute budget for streaming sessions: worker-seconds per second",
            registry=r,
        )
        self.capacity_sessions = Gauge(
            "ht_capacity_sessions",
            "Sessions at the bundle's default rates that fit the compute budget",
            registry=r,
        )
        self.capacity_load = Gauge(
            "ht_capacity_load_worker_seconds",
            "Compute the admitted sessions need: worker-seconds per second",
            registry=r,
        )
        r.register(_GuardCollector())

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _GuardCollector:
    """The HTTP deadline guard's process-wide counts (ht_service.server.guard)."""

    def collect(self) -> Any:
        from ht_service.server import guard

        closed = CounterMetricFamily(
            "ht_http_deadline_closes",
            "HTTP connections aborted because a request's headers or body arrived too slowly",
            labels=["phase"],
        )
        counts = guard.closed_counts()
        for phase in ("header", "body"):
            closed.add_metric([phase], counts.get(phase, 0))
        yield closed
        arriving = GaugeMetricFamily(
            "ht_http_requests_arriving", "HTTP connections whose request is still arriving"
        )
        arriving.add_metric([], guard.open_requests())
        yield arriving
