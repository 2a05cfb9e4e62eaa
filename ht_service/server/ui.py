"""The live page: ``/ui`` (what each streaming session hears, sees and does) and its read-only
data endpoint ``/ui/api/live`` (docs/viewing.md).

The page costs the inference path nothing it would notice. It never touches a session's locks
or the inference pool: a thin ASGI tap on ``/v1/stream`` reads the protocol messages as they pass
(the same bytes the handler gets; the tap only keeps references and small summaries). Chunks
(actions, frame times, timings, skipped ticks) and errors (``superseded``, ``busy``) are always
summarised, about 2 us per message; the audio blocks and frames a viewer needs are kept only
while someone has polled the page in the last ``WATCH_S`` seconds. The spectrogram of a chunk's
window is computed on demand, off the event loop, from the audio the session received, with the
bundle's own frontend (``ht_service.frontend``, the function serving uses), once per new chunk
of the session being looked at.

Everything here is read on the event loop, where the tap writes it: no locks.
"""

from __future__ import annotations

import asyncio
import base64
import collections
import io
import logging
import math
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.requests import HTTPConnection

from ht_service import wire
from ht_service.server.deps import State
from ht_service.server.errors import ApiError

__all__ = ["LiveRegistry", "install_ui", "router", "ui_auth_check", "ui_guard"]

log = logging.getLogger("ht_service.server")

STATIC_DIR = Path(__file__).resolve().parent / "static"
COOKIE = "ht_ui_token"
WATCH_S = 10.0  # keep audio and frames for this long after the last poll of the page
LATENCY_WINDOW_S = 60.0
KEEP_CLOSED = 8  # closed sessions still listed (greyed out)
FRAMES_KEPT = 64
AUDIO_MARGIN_S = 1.0  # audio kept beyond the model's window
THUMB_PX = 192
_STATIC_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html"}


@dataclass(eq=False)
class SessionView:
    """What the tap has seen of one ``/v1/stream`` connection."""

    key: int
    opened: float
    client: str
    hello: dict[str, Any] | None = None
    welcome: dict[str, Any] | None = None
    closed: float | None = None
    close_code: int | None = None
    close_reason: str = ""
    messages_in: int = 0
    audio_blocks: int = 0
    frames_received: int = 0
    acts: int = 0
    chunks: int = 0
    skipped_ticks: int = 0
    superseded: int = 0
    errors: collections.Counter = field(default_factory=collections.Counter)
    last_chunk: dict[str, Any] | None = None
    last_chunk_wall: float | None = None
    # (wall time, total_ms, compute_ms, queue_ms) of each chunk
    latency: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4096))
    # kept only while watched: (capture_time, jpeg bytes or RGB array), (first_sample, samples)
    frames: collections.deque = field(default_factory=lambda: collections.deque(maxlen=FRAMES_KEPT))
    audio: collections.deque = field(default_factory=collections.deque)
    audio_samples: int = 0
    cache: dict[str, Any] = field(default_factory=dict)

    @property
    def session_id(self) -> str:
        if self.welcome and isinstance(self.welcome.get("session_id"), str):
            return self.welcome["session_id"]
        return f"c{self.key}"

    @property
    def opened_session(self) -> bool:
        return self.welcome is not None


class LiveRegistry:
    """The sessions the tap sees, newest last; closed ones are kept for a while."""

    def __init__(self) -> None:
        self.sessions: dict[int, SessionView] = {}
        self._keys = 0
        self.last_watched = -math.inf
        self.tap_seconds = 0.0  # time spent in the tap (all messages), for the cost report
        self.tap_messages = 0

    @property
    def watched(self) -> bool:
        return time.monotonic() - self.last_watched < WATCH_S

    def open(self, scope: dict[str, Any]) -> SessionView:
        self._keys += 1
        client = scope.get("client")
        addr = f"{client[0]}:{client[1]}" if client else "local"
        view = SessionView(key=self._keys, opened=time.time(), client=addr)
        self.sessions[view.key] = view
        return view

    def close(self, view: SessionView) -> None:
        if view.closed is None:
            view.closed = time.time()
        view.frames.clear()
        view.audio.clear()
        view.audio_samples = 0
        view.cache.clear()
        closed = [v for v in self.sessions.values() if v.closed is not None]
        for v in closed[:-KEEP_CLOSED]:
            self.sessions.pop(v.key, None)

    def find(self, session_id: str | None) -> SessionView | None:
        views = list(self.sessions.values())
        if session_id:
            for v in views:
                if v.session_id == session_id:
                    return v
        live = [v for v in views if v.closed is None and v.opened_session]
        return (live or [v for v in views if v.opened_session] or [None])[-1]

    # -- the tap (event loop; must be cheap and must never raise) --------------------------

    def on_receive(self, view: SessionView, data: bytes) -> None:
        t0 = time.perf_counter()
        try:
            view.messages_in += 1
            if view.hello is not None and not self.watched:
                # not watched: only count; parsing waits until someone looks
                return
            msg = wire.unpack(data, max_bytes=max(len(data), 1))
            if not isinstance(msg, dict):
                return
            kind = msg.get("type")
            if kind == "hello" and view.hello is None:
                view.hello = {k: v for k, v in msg.items() if k != "token"}
            elif kind == "audio":
                view.audio_blocks += 1
                self._keep_audio(view, msg)
            elif kind == "frame":
                view.frames_received += 1
                raw = msg.get("jpeg", msg.get("image"))
                if isinstance(msg.get("capture_time"), (int, float)) and raw is not None:
                    view.frames.append((float(msg["capture_time"]), raw))
            elif kind == "act":
                view.acts += 1
        except Exception:  # a bad message is the handler's business, not the tap's
            pass
        finally:
            self.tap_seconds += time.perf_counter() - t0
            self.tap_messages += 1

    def _keep_audio(self, view: SessionView, msg: dict[str, Any]) -> None:
        hello = view.hello
        if not hello or not isinstance(msg.get("first_sample_index"), int):
            return
        channels, dtype = int(hello["audio_channels"]), str(hello["audio_dtype"])
        if "pcm" in msg and isinstance(msg["pcm"], bytes):
            samples = np.frombuffer(msg["pcm"], dtype=np.dtype(dtype).newbyteorder("<"))
            samples = samples.reshape(-1, channels)
        elif isinstance(msg.get("samples"), np.ndarray):
            samples = msg["samples"].reshape(-1, channels)
        else:
            return
        view.audio.append((int(msg["first_sample_index"]), samples))
        view.audio_samples += samples.shape[0]
        welcome = view.welcome or {}
        window_s = float(welcome.get("audio_window_s") or 2.5)
        keep = int((window_s + AUDIO_MARGIN_S) * float(hello["audio_rate_hz"]))
        while view.audio and view.audio_samples - view.audio[0][1].shape[0] >= keep:
            view.audio_samples -= view.audio.popleft()[1].shape[0]

    def on_send(self, view: SessionView, data: bytes) -> None:
        t0 = time.perf_counter()
        try:
            msg = wire.unpack(data, max_bytes=max(len(data), 1))
            if not isinstance(msg, dict):
                return
            kind = msg.get("type")
            if kind == "chunk":
                view.chunks += 1
                view.skipped_ticks += int(msg.get("skipped_ticks") or 0)
                timings = msg.get("timings") or {}
                now = time.time()
                view.latency.append(
                    (
                        now,
                        float(timings.get("total_ms", math.nan)),
                        float(timings.get("compute_ms", math.nan)),
                        float(timings.get("queue_ms", math.nan)),
                    )
                )
                view.last_chunk = msg
                view.last_chunk_wall = now
            elif kind == "error":
                code = str(msg.get("code"))
                view.errors[code] += 1
                if code == "superseded":
                    view.superseded += 1
            elif kind == "welcome":
                view.welcome = msg
        except Exception:
            pass
        finally:
            self.tap_seconds += time.perf_counter() - t0
            self.tap_messages += 1


class StreamTap:
    """ASGI middleware: passes ``/v1/stream`` traffic through unchanged, showing each message
    to the registry on the way."""

    def __init__(self, app: Any, registry: LiveRegistry, path: str = "/v1/stream") -> None:
        self.app = app
        self.registry = registry
        self.path = path

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope.get("type") != "websocket" or scope.get("path") != self.path:
            await self.app(scope, receive, send)
            return
        reg = self.registry
        view = reg.open(scope)

        async def tapped_receive() -> dict[str, Any]:
            message = await receive()
            data = message.get("bytes")
            if data:
                reg.on_receive(view, data)
            elif message.get("type") == "websocket.disconnect" and view.close_code is None:
                view.close_code = message.get("code")
            return message

        async def tapped_send(message: dict[str, Any]) -> None:
            data = message.get("bytes")
            if data:
                reg.on_send(view, data)
            elif message.get("type") == "websocket.close":
                view.close_code = message.get("code")
                view.close_reason = str(message.get("reason") or "")
            await send(message)

        try:
            await self.app(scope, tapped_receive, tapped_send)
        finally:
            reg.close(view)


# -- snapshots for the page --------------------------------------------------------------------


def _finite(x: Any) -> float | None:
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _quantile(values: list[float], q: float) -> float | None:
    vals = [v for v in values if math.isfinite(v)]
    if not vals:
        return None
    return float(np.quantile(np.asarray(vals), q))


def _json_safe(x: Any) -> Any:
    """NaN and infinities as null (JSON has neither); numpy scalars as Python numbers."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, bytes):
        return None
    return x


def _listed(v: SessionView) -> bool:
    """Sessions that opened, and connections the server refused (1013: full, not ready)."""
    return v.opened_session or (v.closed is not None and v.close_code == 1013)


def _admission(v: SessionView) -> str:
    if v.welcome is not None:
        return "admitted"
    if v.closed is not None:
        return f"refused ({v.close_code}): {v.close_reason}" if v.close_code == 1013 else "closed"
    return "waiting for hello" if v.hello is None else "deciding"


def _session_row(v: SessionView) -> dict[str, Any]:
    hello = v.hello or {}
    return {
        "session_id": v.session_id,
        "robot_id": hello.get("robot_id"),
        "client": v.client,
        "mode": hello.get("mode", "request"),
        "admission": _admission(v),
        "open": v.closed is None,
        "opened": v.opened,
        "closed": v.closed,
        "close_code": v.close_code,
        "chunks": v.chunks,
        "last_chunk_age_s": None if v.last_chunk_wall is None else time.time() - v.last_chunk_wall,
    }


def _spectrogram_job(
    blocks: list[tuple[int, np.ndarray]],
    end_sample: int,
    rate: int,
    config: Any,
    mask: list[bool] | None,
) -> np.ndarray | None:
    """The (T, F) window ending at capture index ``end_sample`` from the kept blocks (gaps
    zero-filled as the streaming frontend fills them)."""
    from ht_service import frontend as fe

    if not blocks:
        return None
    first = blocks[0][0]
    end = min(end_sample, blocks[-1][0] + blocks[-1][1].shape[0])
    if end <= first:
        return None
    channels = blocks[0][1].shape[1]
    dtype = blocks[0][1].dtype.newbyteorder("=")
    buf = np.zeros((end - first, channels), dtype=dtype)
    if dtype.kind == "u":  # a gap is silence: the ADC's mid-scale, not 0
        buf[:] = np.iinfo(dtype).max // 2 + 1
    for start, samples in blocks:
        a, b = start - first, min(start - first + samples.shape[0], end - first)
        if b > a:
            buf[a:b] = samples[: b - a]
    spec = fe.spectrogram(buf, rate, config, channel_mask=mask)
    return np.asarray(spec[0], dtype=np.float32)


def _encode_spec(spec: np.ndarray) -> dict[str, Any]:
    lo, hi = float(np.min(spec)), float(np.max(spec))
    q = np.zeros(spec.shape, np.uint8) if hi <= lo else (spec - lo) / (hi - lo) * 255.0
    data = np.clip(np.round(q), 0, 255).astype(np.uint8)
    return {
        "t": int(spec.shape[0]),
        "f": int(spec.shape[1]),
        "min": lo,
        "max": hi,
        "data": base64.b64encode(data.tobytes()).decode("ascii"),
    }


def _thumbnail(raw: Any) -> str | None:
    from PIL import Image

    try:
        img = Image.open(io.BytesIO(raw)) if isinstance(raw, bytes) else Image.fromarray(raw)
        img = img.convert("RGB")
        img.thumbnail((THUMB_PX, THUMB_PX))
        out = io.BytesIO()
        img.save(out, format="JPEG", quality=80)
    except Exception:
        return None
    return "data:image/jpeg;base64," + base64.b64encode(out.getvalue()).decode("ascii")


def _match_frames(view: SessionView, times: list[float]) -> list[tuple[float, Any]]:
    kept = {t: raw for t, raw in view.frames}
    return [(t, kept.get(t)) for t in times]


def _capacity(state: Any) -> dict[str, Any] | None:
    """The admission controller's report (``state.capacity.snapshot()``) where there is one."""
    cap = getattr(state, "capacity", None)
    if cap is None or not hasattr(cap, "snapshot"):
        return None
    try:
        return dict(cap.snapshot())
    except Exception:
        return None


def _length(x: Any) -> int | None:
    try:
        return None if x is None else len(x)
    except TypeError:
        return None


def _demand_fraction(state: Any, hello: dict[str, Any]) -> float | None:
    """This session's share of the compute budget, as admission counts it alone (its encoder
    calls not batched with other sessions')."""
    cap = getattr(state, "capacity", None)
    try:
        h = hello.get("h") or getattr(state.policy, "default_h", 1)
        demand = cap.demand(float(hello["camera_rate_hz"]), int(h))
        cost = cap.cost(demand, 1.0)  # worker-seconds per second, its encoder calls unbatched
        return float(cost / cap.budget) if cap.budget > 0 else None
    except Exception:
        return None


class LiveUi:
    """The endpoint's logic (kept out of the route functions so tests can call it)."""

    def __init__(self, state: Any, registry: LiveRegistry) -> None:
        self.state = state
        self.registry = registry

    def server(self) -> dict[str, Any]:
        st = self.state
        policy = st.policy
        pool = getattr(st, "pool", None)
        return {
            "ready": bool(st.ready),
            "not_ready_reason": st.not_ready_reason or None,
            "default_bundle": bool(st.default_bundle),
            "default_bundle_warning": (
                "serving the DEFAULT bundle: a tiny model trained on synthetic episodes, for "
                "checking the plumbing only; set HT_BUNDLE to serve your own"
                if st.default_bundle
                else None
            ),
            "bundle_path": str(st.bundle_dir),
            "bundle_id": getattr(policy, "bundle_id", None),
            "variant": getattr(policy, "variant", None),
            "horizon": getattr(policy, "horizon", None),
            "sessions": int(st.sessions),
            "max_sessions": int(st.settings.max_sessions),
            "admission": (
                "full: new sessions are refused (1013)"
                if st.sessions >= st.settings.max_sessions
                else "open"
            ),
            "capacity": _capacity(st),
            "pending_connections": _length(getattr(st, "pending", None)),
            "infer_workers": int(st.infer_workers),
            "ort_threads": int(st.ort_threads),
            "in_flight": int(pool.in_flight) if pool is not None else None,
            "max_queue": int(pool.max_queue) if pool is not None else None,
            "uptime_s": time.time() - float(st.started),
            "tap": {
                "messages": self.registry.tap_messages,
                "seconds": self.registry.tap_seconds,
                "us_per_message": (
                    1e6 * self.registry.tap_seconds / self.registry.tap_messages
                    if self.registry.tap_messages
                    else None
                ),
            },
            "server_time": time.time(),
        }

    async def snapshot(self, session_id: str | None, with_frames: bool = True) -> dict[str, Any]:
        self.registry.last_watched = time.monotonic()
        views = list(self.registry.sessions.values())
        out: dict[str, Any] = {
            "server": self.server(),
            "sessions": [_session_row(v) for v in views if _listed(v)],
            "selected": None,
        }
        view = self.registry.find(session_id)
        if view is not None:
            out["selected"] = await self._detail(view, with_frames)
        return out

    async def _detail(self, v: SessionView, with_frames: bool) -> dict[str, Any]:
        now = time.time()
        lat = [x for x in v.latency if now - x[0] <= LATENCY_WINDOW_S]
        totals = [x[1] for x in lat]
        hello = v.hello or {}
        welcome = v.welcome or {}
        d: dict[str, Any] = {
            **_session_row(v),
            "hello": {
                k: hello.get(k)
                for k in (
                    "audio_channels",
                    "audio_rate_hz",
                    "audio_dtype",
                    "camera_rate_hz",
                    "h",
                    "mic_latency_s",
                )
            },
            "demand_fraction": _demand_fraction(self.state, hello) if hello else None,
            "horizon": welcome.get("horizon"),
            "control_rate_hz": welcome.get("control_rate_hz"),
            "frame_offsets": welcome.get("frame_offsets"),
            "close_reason": v.close_reason or None,
            "counts": {
                "messages_in": v.messages_in,
                "audio_blocks": v.audio_blocks,
                "frames": v.frames_received,
                "acts": v.acts,
                "chunks": v.chunks,
                "skipped_ticks": v.skipped_ticks,
                "superseded": v.superseded,
                "errors": dict(v.errors),
            },
            "latency": {
                "window_s": LATENCY_WINDOW_S,
                "t": [round(x[0] - now, 3) for x in lat],
                "total_ms": [_finite(x[1]) for x in lat],
                "p50_ms": _quantile(totals, 0.5),
                "p99_ms": _quantile(totals, 0.99),
                "max_ms": _quantile(totals, 1.0),
            },
            "chunk": None,
            "spectrogram": None,
            "frames": [],
        }
        c = v.last_chunk
        if c is None:
            return d
        actions = np.asarray(c.get("actions"), dtype=np.float64)
        d["chunk"] = {
            "request_id": c.get("request_id"),
            "tick": c.get("tick"),
            "observation_time": c.get("observation_time"),
            "actions": [[_finite(x) for x in row] for row in actions.reshape(-1, 6).tolist()],
            "h": c.get("h"),
            "control_dt_s": c.get("control_dt_s"),
            "frame_times": c.get("frame_times"),
            "audio_end_sample": c.get("audio_end_sample"),
            "audio_real_fraction": c.get("audio_real_fraction"),
            "audio_gap_fraction": c.get("audio_gap_fraction"),
            "timings": c.get("timings"),
            "age_s": now - (v.last_chunk_wall or now),
        }
        key = (v.chunks, c.get("audio_end_sample"))
        if v.cache.get("spec_key") != key:
            v.cache["spec_key"] = key
            v.cache["spec"] = await self._spectrogram(v, c)
        d["spectrogram"] = v.cache.get("spec")
        if with_frames:
            d["frames"] = await self._frames(v, list(c.get("frame_times") or []))
        return d

    async def _spectrogram(self, v: SessionView, c: dict[str, Any]) -> dict[str, Any] | None:
        policy = self.state.policy
        end = c.get("audio_end_sample")
        if policy is None or not policy.uses_audio or not isinstance(end, int) or not v.audio:
            return None
        hello = v.hello or {}
        blocks = list(v.audio)  # a snapshot; the job runs in a thread
        try:
            spec = await asyncio.to_thread(
                _spectrogram_job,
                blocks,
                end,
                int(hello["audio_rate_hz"]),
                policy.frontend_config,
                hello.get("channel_mask"),
            )
        except Exception as exc:
            log.debug("live page: spectrogram failed: %r", exc)
            return None
        if spec is None:
            return None
        out = _encode_spec(spec)
        out["end_sample"] = end
        window_s = v.welcome.get("audio_window_s") if v.welcome else None
        out["window_s"] = window_s
        # audio sent before anyone watched is not kept: the page greys out that part
        span = float(window_s or 0.0) * float(hello["audio_rate_hz"])
        out["kept_fraction"] = 1.0 if span <= 0 else min(1.0, (end - blocks[0][0]) / span)
        return out

    async def _frames(self, v: SessionView, times: list[float]) -> list[dict[str, Any]]:
        thumbs: dict[float, str | None] = v.cache.setdefault("thumbs", {})
        todo = [
            (t, raw) for t, raw in _match_frames(v, times) if raw is not None and t not in thumbs
        ]
        if todo:
            made = await asyncio.to_thread(lambda: [(t, _thumbnail(raw)) for t, raw in todo])
            thumbs.update(made)
        for t in [t for t in thumbs if t not in times][:-32]:
            thumbs.pop(t, None)
        offsets = (v.welcome or {}).get("frame_offsets") or [None] * len(times)
        return [
            {"capture_time": t, "offset": off, "src": thumbs.get(t)}
            for t, off in zip(times, offsets, strict=False)
        ]


# -- auth and routes ---------------------------------------------------------------------------


def ui_auth_check(state: Any, request: Request) -> None:
    """The service's bearer token (header), or the page's cookie holding it; with no token the
    service's own rule (loopback clients only) applies."""
    token = getattr(state.settings, "token", None)
    cookie = request.cookies.get(COOKIE)
    if token and "authorization" not in request.headers and cookie is not None:
        if state.token_ok(cookie):
            return
        state.metrics.errors_total.labels(kind="unauthorized").inc()
        raise ApiError(401, "unauthorized", "bad token in the page's cookie; log in again at /ui")
    state.http_auth(request)


_LOGIN = """<!doctype html><html><head><meta charset="utf-8"><title>hearing-touch</title>
<link rel="stylesheet" href="/ui/login.css"></head><body class="login">
<form method="post" action="/ui/login"><h1>hearing-touch live</h1>
<p>{message}</p><input type="password" name="token" id="token" placeholder="HT_TOKEN"
autofocus><button type="submit" id="login">open</button></form></body></html>"""


def install_ui(app: FastAPI, state: Any = None, auth: Any = None) -> LiveRegistry:
    """Add the ``/v1/stream`` tap and the page's :data:`router` to ``app``; returns the
    registry. Idempotent (``create_app`` does it). The routes take the service state and the
    token check as dependencies, so ``state`` and ``auth`` are not needed (accepted for
    callers that pass them)."""
    existing = getattr(app.state, "ht_ui", None)
    if existing is not None:
        return existing
    registry = LiveRegistry()
    app.state.ht_ui = registry
    app.add_middleware(StreamTap, registry=registry)
    app.include_router(router)
    return registry


def live_view(conn: HTTPConnection, state: State) -> LiveUi:
    """The page's logic over the app's state and the tap's registry (made on first use)."""
    view = getattr(conn.app.state, "ht_ui_view", None)
    if view is None:
        view = conn.app.state.ht_ui_view = LiveUi(state, conn.app.state.ht_ui)
    return view


def ui_guard(request: Request, state: State) -> None:
    """The token (header) or the login cookie: the page's routes and the API document."""
    ui_auth_check(state, request)


LiveView = Annotated[LiveUi, Depends(live_view)]
router = APIRouter(include_in_schema=False)


def _asset(name: str) -> Response:
    path = STATIC_DIR / name
    if path.suffix not in _STATIC_TYPES or not path.is_file():
        raise ApiError(404, "not_found", f"no asset {name!r}")
    return Response(
        path.read_bytes(),
        media_type=_STATIC_TYPES[path.suffix],
        headers={"Cache-Control": "no-cache"},
    )


@router.get("/ui")
async def page(request: Request, state: State) -> Response:
    try:
        ui_auth_check(state, request)
    except ApiError as exc:
        if exc.status != 401:
            raise
        msg = "this server needs its token (HT_TOKEN)"
        if request.cookies.get(COOKIE):
            msg = "that token was not accepted"
        return HTMLResponse(_LOGIN.format(message=msg), status_code=401)
    return _asset("index.html")


@router.get("/")
async def root() -> Response:
    return RedirectResponse("/ui", status_code=307)


@router.get("/ui/login.css")
async def login_css() -> Response:
    return _asset("style.css")  # no data in it: the login page needs it before the token


@router.post("/ui/login")
async def login(request: Request, state: State) -> Response:
    body = (await request.body())[:4096].decode("utf-8", errors="replace")
    token = (urllib.parse.parse_qs(body).get("token") or [""])[0]
    if not state.token_ok(token):
        state.metrics.errors_total.labels(kind="unauthorized").inc()
        return HTMLResponse(_LOGIN.format(message="that token was not accepted"), status_code=401)
    resp = RedirectResponse("/ui", status_code=303)
    # path "/": the API's own docs page (/docs, /openapi.json) accepts the cookie too
    resp.set_cookie(COOKIE, token, httponly=True, samesite="strict", path="/")
    return resp


@router.get("/ui/static/{name}", dependencies=[Depends(ui_guard)])
async def static(name: str) -> Response:
    return _asset(name)


@router.get("/ui/api/live", dependencies=[Depends(ui_guard)])
async def live(ui: LiveView, session: str | None = None, frames: int = 1) -> JSONResponse:
    snap = await ui.snapshot(session, with_frames=bool(frames))
    return JSONResponse(_json_safe(snap), headers={"Cache-Control": "no-store"})
