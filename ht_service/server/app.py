"""The FastAPI app behind ``uvicorn ht_service:app`` (docs/serving.md, docs/protocol.md)."""

from __future__ import annotations

import contextlib
import hmac
import logging
import os
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, FastAPI, Request, WebSocket
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, Response

from client import contract
from client.contract import PROTOCOL_VERSION, REPLICA_HEADER
from ht_service.bundle import (
    DEFAULT_BUNDLE_DIR,
    BundleError,
    bundle_id,
    load_manifest,
    verify_bundle,
)
from ht_service.policy.provenance import manifest_weights
from ht_service.server import act, guard, jobs, stream
from ht_service.server.deps import Authorized, State
from ht_service.server.errors import (
    CLIENT_GONE,
    ERROR_RESPONSES,
    ApiError,
    QuietDisconnectMiddleware,
    install_error_handlers,
)
from ht_service.server.jobs import JobManager
from ht_service.server.metrics import Metrics
from ht_service.server.pool import InferencePool
from ht_service.server.settings import Settings, bind_is_loopback, detect_bind_host
from ht_service.server.ui import install_ui, ui_guard

log = logging.getLogger("ht_service.server")

__all__ = ["ServiceState", "create_app"]

PolicyFactory = Callable[[Path, Settings], Any]


def _default_policy_factory(bundle_dir: Path, settings: Settings) -> Any:
    from ht_service.runtime import BundlePolicy

    # None: BundlePolicy's default, runtime.default_threads() (ServiceState resolves the same)
    return BundlePolicy(
        bundle_dir, threads=settings.ort_threads, verify=False, device=settings.device
    )


def _is_loopback_addr(addr: Any) -> bool:
    if not addr:
        return True  # in-process transports (tests) have no socket address
    host = addr[0] if isinstance(addr, (list, tuple)) else addr
    return bind_is_loopback(str(host))


class ServiceState:
    """Everything the endpoints share: settings, the loaded policy, the pool, the jobs."""

    def __init__(self, settings: Settings, policy_factory: PolicyFactory | None = None) -> None:
        self.settings = settings
        self.metrics = Metrics()
        from ht_service.runtime import default_threads, default_workers

        self.ort_threads = settings.ort_threads or default_threads()
        self.infer_workers = settings.infer_workers or default_workers(self.ort_threads)
        self.pool = InferencePool(
            self.infer_workers, settings.max_queue, self.metrics, settings.debug_infer_delay_s
        )
        self.policy_factory = policy_factory or _default_policy_factory
        self.default_bundle = settings.bundle is None
        self.bundle_dir = (settings.bundle or DEFAULT_BUNDLE_DIR).resolve()
        self.policy: Any = None
        self.manifest: dict[str, Any] | None = None
        self.ready = False
        self.not_ready_reason = "loading the bundle"
        self.sessions = 0
        from ht_service.server.warm import KeepWarm

        self.keep_warm = KeepWarm(settings.keep_warm, gauge=self.metrics.keep_warm_threads)
        self.audio_window_s: float | None = None
        self.started = time.time()
        self.jobs: Any = None
        self._token = settings.token.encode("utf-8") if settings.token else None
        from ht_service.server.stream import PendingHellos

        self.pending = PendingHellos(
            settings.max_pending, settings.max_pending_per_peer, self.metrics
        )
        self.capacity: Any = None  # ht_service.server.capacity.Capacity, once loaded

    @property
    def has_token(self) -> bool:
        return self._token is not None

    # -- auth ----------------------------------------------------------------------------

    def token_ok(self, given: str) -> bool:
        if self._token is None:
            return True
        return hmac.compare_digest(given.encode("utf-8"), self._token)

    def _remote_without_token(self, scope: dict[str, Any]) -> bool:
        if self._token is not None or self.settings.allow_remote:
            return False
        return not (
            _is_loopback_addr(scope.get("server")) and _is_loopback_addr(scope.get("client"))
        )

    def http_auth(self, request: Request) -> None:
        """Dependency for every endpoint but /healthz."""
        if self._remote_without_token(request.scope):
            raise ApiError(
                403,
                "forbidden",
                "this server has no token and only answers loopback clients; "
                "set HT_TOKEN (or HT_ALLOW_REMOTE=1)",
            )
        if self._token is None:
            return
        header = request.headers.get("authorization", "")
        scheme, _, value = header.partition(" ")
        if scheme.lower() != "bearer" or not value or not self.token_ok(value.strip()):
            self.metrics.errors_total.labels(kind="unauthorized").inc()
            raise ApiError(
                401,
                "unauthorized",
                "missing or bad bearer token (header 'Authorization: Bearer <token>')",
                headers={"WWW-Authenticate": "Bearer"},
            )

    def ws_auth(self, ws: WebSocket) -> str:
        """'ok', 'bad' (wrong header token), 'remote' or 'need_hello' (token must be in hello)."""
        if self._remote_without_token(ws.scope):
            return "remote"
        if self._token is None:
            return "ok"
        header = ws.headers.get("authorization")
        if header is None:
            return "need_hello"
        scheme, _, value = header.partition(" ")
        if scheme.lower() == "bearer" and value and self.token_ok(value.strip()):
            return "ok"
        return "bad"

    # -- loading -------------------------------------------------------------------------

    def check_bind(self) -> None:
        host = detect_bind_host(self.settings)
        if not bind_is_loopback(host) and self._token is None and not self.settings.allow_remote:
            raise RuntimeError(
                f"refusing to serve on {host!r} (beyond loopback) without a token: "
                "set HT_TOKEN, or HT_ALLOW_REMOTE=1 to allow it explicitly"
            )

    def verify(self) -> None:
        """Fast, synchronous checks at startup: a bad HT_BUNDLE fails the start at once."""
        d = self.bundle_dir
        if self.default_bundle and not (d / "manifest.json").is_file():
            raise BundleError(
                f"no HT_BUNDLE set and the default bundle {d} is missing; "
                "build it with `ht bundle build-default` or set HT_BUNDLE"
            )
        if self.settings.verify_bundle:
            report = verify_bundle(d, check_graphs=False)
            if not report.ok:
                raise BundleError(f"bundle {d} failed verification: {'; '.join(report.problems)}")
        self.manifest = load_manifest(d)

    def load(self) -> None:
        """Slow part (in a thread): ONNX Runtime sessions and a warm-up inference."""
        try:
            t0 = time.perf_counter()
            policy = self.policy_factory(self.bundle_dir, self.settings)
            policy.warm_up()
            with contextlib.suppress(Exception):
                self.audio_window_s = float(policy.audio_window_s)
            self.capacity = self._capacity(policy)
            self.policy = policy
            self.ready = True
            self.not_ready_reason = ""
            log.info(
                "bundle %s loaded and warmed up in %.2f s (variant %s, H=%d, id %s)%s",
                self.bundle_dir,
                time.perf_counter() - t0,
                policy.variant,
                policy.horizon,
                policy.bundle_id[:12],
                " [DEFAULT BUNDLE: a tiny model trained on synthetic episodes; "
                "set HT_BUNDLE to serve your own]"
                if self.default_bundle
                else "",
            )
        except Exception as exc:
            self.not_ready_reason = f"bundle failed to load: {type(exc).__name__}: {exc}"
            log.exception("bundle failed to load")

    def _capacity(self, policy: Any) -> Any:
        """Time the jobs a session causes on this bundle, here, and size the budget."""
        from ht_service.server.capacity import Capacity, measure_costs

        costs = measure_costs(
            policy, max_rows=self.settings.batch_max if self.settings.batch else 1
        )
        cap = Capacity(
            self.infer_workers,
            costs,
            camera_rate_hz=policy.camera_rate_hz,
            control_rate_hz=policy.control_rate_hz,
            default_h=policy.default_h,
            configured_sessions=self.settings.capacity,
            enabled=self.settings.admission,
            frame_skip=self.settings.frame_skip,
        )
        self.metrics.capacity_budget.set(cap.budget)
        # read at each scrape: the estimate follows the batch sizes the sessions' calls show
        self.metrics.capacity_sessions.set_function(lambda: cap.sessions_at_default_rates)
        log.info(
            "capacity: %d session(s) at %.0f Hz camera and %.1f chunks/s (%s; frame %.1f ms "
            "decode + %.1f ms vision, chunk %.1f ms; budget %.2f worker-s/s, %d worker(s)); "
            "admission %s",
            cap.sessions_at_default_rates,
            cap.camera_rate_hz,
            cap.control_rate_hz / max(1, cap.default_h),
            "configured" if cap.configured else "measured",
            costs.frame_decode_s * 1e3,
            costs.vision_s * 1e3,
            costs.chunk_s * 1e3,
            cap.budget,
            cap.workers,
            "on" if cap.enabled else "off",
        )
        return cap


def replica_id() -> str:
    """This serving process, as `host:pid`: names the replica behind a load balancer."""
    return f"{socket.gethostname()}:{os.getpid()}"


class _ReplicaHeader:
    """Adds `X-HT-Replica: host:pid` to every HTTP response and WebSocket accept, so a client
    behind a load balancer can tell which replica served it (docs/serving.md, *Scale-out*)."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.value = replica_id().encode("latin-1", "replace")
        self.name = REPLICA_HEADER.lower().encode("latin-1")

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return

        async def send_named(message: dict) -> None:
            if message["type"] in ("http.response.start", "websocket.accept"):
                headers = [*message.get("headers", ()), (self.name, self.value)]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_named)


class _QuietUvicornLog(logging.Filter):
    """uvicorn logs a traceback for a WebSocket text frame that is not UTF-8 (it closes the
    connection with 1007 itself): a client's fault, so one warning line without it. And when a
    client left before its response could be written (QuietDisconnectMiddleware dropped the
    write), its "ASGI callable returned without completing response" is not an error."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = str(record.msg)
        if msg.startswith("ASGI callable returned without completing") and CLIENT_GONE.get():
            return False
        if msg.startswith("Invalid UTF-8 sequence received from client"):
            record.msg = "WebSocket text frame with invalid UTF-8 from a client: closed with 1007"
            record.args = ()
            record.exc_info = None
            record.exc_text = None
            record.levelno = logging.WARNING
            record.levelname = "WARNING"
        return True


def _setup_logging() -> None:
    """Give the service's logger a handler (uvicorn configures only its own), unless the
    application has configured logging already."""
    uv = logging.getLogger("uvicorn.error")
    if not any(isinstance(f, _QuietUvicornLog) for f in uv.filters):
        uv.addFilter(_QuietUvicornLog())
    pkg = logging.getLogger("ht_service")
    if pkg.handlers or logging.getLogger().handlers:
        return
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s:     [%(name)s] %(message)s"))
    pkg.addHandler(handler)
    pkg.setLevel(logging.INFO)


# -- the routers: health, model and the docs (act, stream and score have their own modules) ---

health = APIRouter(tags=["health"])


@health.get("/healthz", response_model=contract.Health)
@health.head("/healthz", response_model=contract.Health, operation_id="healthz_head")
async def healthz() -> dict[str, Any]:
    """Liveness: never needs a token; answers while the event loop runs, even when busy."""
    return {"status": "ok"}


@health.get(
    "/readyz",
    response_model=contract.Readiness,
    dependencies=Authorized,
    responses={503: {"model": contract.Readiness, "description": "not ready (the reason)"}},
)
async def readyz(state: State) -> JSONResponse:
    """Readiness, load and capacity."""
    if state.ready:
        return JSONResponse(
            {
                "ready": True,
                "bundle_id": state.policy.bundle_id,
                "default_bundle": state.default_bundle,
                "sessions": state.sessions,
                "max_sessions": state.settings.max_sessions,
                "pending_connections": len(state.pending),
                "capacity": state.capacity.snapshot(),
            }
        )
    return JSONResponse({"ready": False, "reason": state.not_ready_reason}, status_code=503)


@health.get(
    "/metrics",
    dependencies=Authorized,
    response_class=Response,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
async def metrics(state: State) -> Response:
    """Prometheus text format."""
    return Response(state.metrics.render(), media_type="text/plain; version=0.0.4")


model = APIRouter(tags=["model"], dependencies=Authorized)

_DEFAULT_BUNDLE_NOTE = (
    "the committed default bundle: a tiny model trained briefly on synthetic episodes, for "
    "checking the plumbing only; set HT_BUNDLE to serve your own"
)


@model.get("/v1/model", response_model=contract.ModelInfo, responses=ERROR_RESPONSES)
async def model_info(state: State) -> dict[str, Any]:
    """The bundle's manifest plus the serving facts: limits, compute, batching."""
    if state.manifest is None:
        raise ApiError(503, "not_ready", state.not_ready_reason)
    settings = state.settings
    out = dict(state.manifest)
    # where each encoder's weights came from; derived for bundles that predate the field
    out["weights"] = manifest_weights(out)
    out["serving"] = contract.ServingInfo(
        bundle_id=bundle_id(state.bundle_dir),
        bundle_path=str(state.bundle_dir),
        default_bundle=state.default_bundle,
        default_bundle_note=_DEFAULT_BUNDLE_NOTE if state.default_bundle else None,
        ready=state.ready,
        replica=replica_id(),
        protocol=PROTOCOL_VERSION,
        audio_window_s=state.audio_window_s,
        limits=contract.ServingLimits(
            max_message_bytes=settings.max_message_bytes,
            max_upload_bytes=settings.max_upload_bytes,
            max_frame_pixels=settings.max_frame_pixels,
            max_frame_side=settings.max_frame_side,
            max_frame_aspect=settings.max_frame_aspect,
            max_sessions=settings.max_sessions,
            max_pending=settings.max_pending,
            max_pending_per_peer=settings.max_pending_per_peer,
            hello_timeout_s=settings.hello_timeout_s,
            session_idle_s=settings.session_idle_s,
            header_timeout_s=settings.header_timeout_s,
            body_timeout_s=settings.body_timeout_s,
            body_min_rate=settings.body_min_rate,
        ),
        compute=contract.ServingCompute(
            infer_workers=state.infer_workers,
            ort_threads=state.ort_threads,
            keep_warm=settings.keep_warm,
            device=settings.device,
            batch=settings.batch,
            batch_max=settings.batch_max,
            batch_wait_ms=settings.batch_wait_ms,
            frame_skip=settings.frame_skip,
        ),
    ).model_dump()
    return out


# the token as for every route, or the live page's login cookie (a browser cannot set the
# header, and /docs fetches /openapi.json from the page)
docs = APIRouter(dependencies=[Depends(ui_guard)], include_in_schema=False)


@docs.get("/openapi.json")
async def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@docs.get("/docs")
async def swagger() -> HTMLResponse:
    return get_swagger_ui_html(openapi_url="/openapi.json", title="hearing-touch policy server")


def _metrics_label(scope: dict[str, Any]) -> str:
    """The route template a request matched (bounded label values), else ``other``."""
    route = scope.get("route")
    return getattr(route, "path", None) or "other"


def create_app(
    settings: Settings | None = None, policy_factory: PolicyFactory | None = None
) -> FastAPI:
    """Build the app. ``settings`` default to the environment (HT_*); ``policy_factory`` is a
    seam for tests (it must return an object with BundlePolicy's interface)."""
    _setup_logging()
    settings = settings or Settings.from_env()
    state = ServiceState(settings, policy_factory)

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        state.check_bind()
        state.verify()
        if state.default_bundle:
            log.warning(
                "HT_BUNDLE is not set: serving the DEFAULT bundle %s (tiny synthetic-data model, "
                "for trying the service out only)",
                state.bundle_dir,
            )
        installed, note = guard.install(settings.http_deadlines)
        log.log(logging.INFO if installed else logging.WARNING, "%s", note)
        state.jobs = JobManager(state)
        loader = threading.Thread(target=state.load, name="ht-load", daemon=True)
        loader.start()
        state.keep_warm.start()
        try:
            yield
        finally:
            state.keep_warm.shutdown()
            state.jobs.shutdown()
            state.pool.shutdown()

    app = FastAPI(
        title="hearing-touch policy server",
        version=str(PROTOCOL_VERSION),
        summary="Audio-visual behaviour cloning policy: single-shot and streaming inference, "
        "offline scoring (docs/protocol.md). Binary bodies are msgpack, numpy arrays as "
        "{'__nd__': [dtype, shape, bytes]}.",
        lifespan=lifespan,
        # served by the docs router, behind the token like every route but /healthz
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )
    app.state.ht = state
    install_error_handlers(app)

    @app.middleware("http")
    async def _metrics_mw(request: Request, call_next: Any) -> Response:
        t0 = time.perf_counter()
        status = 500
        try:
            response = await call_next(request)
            status = response.status_code
            return response
        finally:
            endpoint = _metrics_label(request.scope)
            state.metrics.request_seconds.labels(endpoint=endpoint).observe(
                time.perf_counter() - t0
            )
            state.metrics.requests_total.labels(endpoint=endpoint, status=str(status)).inc()

    app.add_middleware(_ReplicaHeader)
    # outermost of the app's middleware: writes to a connection the client has dropped
    app.add_middleware(QuietDisconnectMiddleware)
    for router in (health, model, act.router, jobs.router, stream.router, docs):
        app.include_router(router)
    install_ui(app)  # the /v1/stream tap and the live page (/ui)
    return app
