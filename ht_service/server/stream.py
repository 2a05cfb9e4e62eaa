"""WebSocket ``/v1/stream``: one streaming session per connection (docs/protocol.md §5)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from fastapi import APIRouter
from pydantic import ValidationError
from starlette.websockets import WebSocket, WebSocketState

from client import contract
from client.contract import PROTOCOL_VERSION
from ht_service import wire
from ht_service.server import batching
from ht_service.server.deps import State
from ht_service.server.errors import clean_message
from ht_service.server.inputs import (
    InputError,
    audio_from_pcm,
    check_audio_array,
    shown,
    validated,
)
from ht_service.server.pool import PoolBusy
from ht_service.server.session import Hello, StreamSession

if TYPE_CHECKING:
    from ht_service.server.app import ServiceState

log = logging.getLogger("ht_service.server")

_MESSAGE_TYPES = frozenset(contract.CLIENT_MESSAGES)
# background encodes stay short, so a chunk never waits long behind one: one frame per session
# per job (a batched job holds one frame of each session that has one)
MAX_FRAMES_PER_JOB = 1
_conn_ids = itertools.count(1)
# close codes that mean "this client sent something wrong": one-line warnings in the log
_CLIENT_FAULTS = frozenset({1003, 1009, 4400, 4409, 4422})


class SessionClose(Exception):
    """Close the session with a WebSocket close code and a reason naming the problem."""

    def __init__(self, code: int, reason: str) -> None:
        reason = clean_message(reason)
        super().__init__(reason)
        self.code = code
        self.reason = reason


class PendingHellos:
    """WebSockets that are open but have not completed their ``hello`` (and so, when the
    server has a token, are not authenticated yet), limited apart from the sessions: at most
    ``per_peer`` from one client address and ``total`` in all. A connection beyond either
    limit closes the *oldest* waiting one of that address (or of all) with 1013, so sockets
    that never say hello cannot hold the door shut: a robot that sends its hello promptly
    always gets in. They never count against ``HT_MAX_SESSIONS`` or the capacity."""

    def __init__(self, total: int, per_peer: int, metrics: Any = None) -> None:
        self.total = int(total)
        self.per_peer = int(per_peer)
        self.metrics = metrics
        self._waiting: OrderedDict[StreamHandler, str] = OrderedDict()
        self._by_peer: Counter[str] = Counter()
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._waiting)

    def enter(self, handler: StreamHandler, peer: str) -> None:
        if self._by_peer[peer] >= self.per_peer:
            oldest = next(h for h, p in self._waiting.items() if p == peer)
            self._evict(oldest, f"more than {self.per_peer} connections from this address")
        if len(self._waiting) >= self.total:
            self._evict(next(iter(self._waiting)), f"more than {self.total} connections")
        self._waiting[handler] = peer
        self._by_peer[peer] += 1
        self._gauge()

    def leave(self, handler: StreamHandler) -> None:
        peer = self._waiting.pop(handler, None)
        if peer is not None:
            self._by_peer[peer] -= 1
            if self._by_peer[peer] <= 0:
                del self._by_peer[peer]
            self._gauge()

    def _evict(self, handler: StreamHandler, why: str) -> None:
        self.leave(handler)
        self.evicted += 1
        if self.metrics is not None:
            self.metrics.refused_total.labels(reason="pending_evicted").inc()
        handler._fail(SessionClose(1013, f"{why} waiting for their hello; try again later"))

    def _gauge(self) -> None:
        if self.metrics is not None:
            self.metrics.pending.set(len(self._waiting))


class _Disconnected(Exception):
    pass


def _reason(text: str) -> str:
    """Close reasons are limited to 123 bytes of UTF-8."""
    b = text.encode("utf-8")
    if len(b) <= 123:
        return text
    return b[:120].decode("utf-8", errors="ignore") + "..."


def _input_close(exc: InputError) -> SessionClose:
    return SessionClose(4422 if exc.status == 422 else 4400, str(exc))


@dataclass
class _Req:
    kind: str  # "act" | "tick"
    request_id: Any
    observation_time: float
    tick: int | None
    received: float


def parse_hello(msg: dict[str, Any], policy_default_h: int, horizon: int) -> Hello:
    """Validate a ``hello`` message with the contract (raises InputError; 422 = values out of
    range; ``h`` must lie in 1..horizon and defaults to the bundle's)."""
    m = validated(contract.Hello, msg, {"horizon": horizon})
    h = policy_default_h if m.h is None else m.h
    latency = 0.0 if m.mic_latency_s is None else m.mic_latency_s
    return Hello(
        m.audio_channels,
        m.audio_rate_hz,
        m.audio_dtype,
        m.camera_rate_hz,
        m.mode,
        h,
        m.channel_mask,
        m.robot_id,
        latency,
    )


class StreamHandler:
    def __init__(self, ws: WebSocket, state: ServiceState) -> None:
        self.ws = ws
        self.state = state
        self.settings = state.settings
        self.metrics = state.metrics
        self.session: StreamSession | None = None
        self._send_lock = asyncio.Lock()
        self._fatal: asyncio.Future[SessionClose] | None = None
        self._running: asyncio.Task[None] | None = None
        self._pending: _Req | None = None
        self._encoding: asyncio.Task[None] | None = None
        self._skipped_ticks = 0
        self._counted = False
        self._admitted = False
        self._audio_arrived = asyncio.Event()  # set by each audio block (see _wait_for_audio)
        self.conn_id = f"c{next(_conn_ids)}"
        client = ws.scope.get("client")
        self.peer = str(client[0]) if isinstance(client, (list, tuple)) and client else "local"

    @property
    def label(self) -> str:
        """How the log names this connection: its session id once it has one."""
        if self.session is not None:
            return f"session {self.session.id}"
        return f"connection {self.conn_id} from {self.peer}"

    # -- entry point ---------------------------------------------------------------------

    async def run(self) -> None:
        await self.ws.accept()
        self._fatal = asyncio.get_running_loop().create_future()
        try:
            await self._serve()
        except SessionClose as c:
            await self._close(c.code, c.reason)
        except _Disconnected as d:
            code = d.args[0] if d.args else None
            if code in (1000, 1001, 1012, 1007):
                # normal, going away, server restart; 1007 (invalid UTF-8) was closed by the
                # WebSocket layer, which logs it already
                log.debug("%s: the connection closed (%s)", self.label, code)
            else:
                log.warning("%s: the client went away without a bye (code %s)", self.label, code)
        except Exception:
            log.exception("%s failed", self.label)
            self.metrics.errors_total.labels(kind="ws_internal").inc()
            await self._close(1011, "internal server error; see the server log")
        finally:
            self.state.pending.leave(self)
            for task in (self._running, self._encoding):
                if task is not None and not task.done():
                    task.cancel()
            if self.session is not None:
                log.info("session %s closed: %s", self.session.id, self.session.close())
            if self._admitted:
                self.state.capacity.release(self.conn_id)
            if self._counted:
                self.state.sessions -= 1
                self.metrics.sessions.dec()
                self.state.keep_warm.release()
                self.metrics.capacity_load.set(self.state.capacity.load)

    async def _close(self, code: int, reason: str) -> None:
        if code not in (1000, 1001):
            self.metrics.errors_total.labels(kind=f"ws_close_{code}").inc()
            level = logging.WARNING if code in _CLIENT_FAULTS else logging.INFO
            log.log(level, "%s: closing (%d): %s", self.label, code, reason)
        if self.ws.application_state == WebSocketState.CONNECTED:
            with contextlib.suppress(Exception):
                async with self._send_lock:
                    await self.ws.close(code, _reason(reason))

    def _fail(self, close: SessionClose) -> None:
        if self._fatal is not None and not self._fatal.done():
            self._fatal.set_result(close)

    # -- receiving -----------------------------------------------------------------------

    async def _receive(self, timeout: float, timeout_reason: str) -> dict[str, Any]:
        assert self._fatal is not None
        recv = asyncio.ensure_future(self.ws.receive())
        done, _ = await asyncio.wait(
            {recv, self._fatal}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED
        )
        if self._fatal in done:
            recv.cancel()
            raise self._fatal.result()
        if recv not in done:
            recv.cancel()
            raise SessionClose(4408, timeout_reason)
        message = recv.result()
        if message["type"] == "websocket.disconnect":
            raise _Disconnected(message.get("code"))
        data = message.get("bytes")
        if data is None:
            raise SessionClose(
                1003, "text frames are not part of the protocol; send binary msgpack"
            )
        limit = self.settings.max_message_bytes
        if len(data) > limit:
            raise SessionClose(1009, f"message of {len(data)} bytes exceeds the limit of {limit}")
        try:
            obj = wire.unpack(data, max_bytes=limit)
        except wire.WireError as exc:
            raise SessionClose(4400, f"bad message: {exc}") from None
        if not isinstance(obj, dict) or not isinstance(obj.get("type"), str):
            raise SessionClose(4400, "bad message: expected a map with a string 'type'")
        kind = obj["type"] if obj["type"] in _MESSAGE_TYPES else "other"
        self.metrics.ws_messages_total.labels(type=kind).inc()  # bounded label values
        return obj

    async def _send(self, obj: dict[str, Any]) -> None:
        data = wire.pack(obj)
        async with self._send_lock:
            if self.ws.application_state != WebSocketState.CONNECTED:
                return
            try:
                await self.ws.send_bytes(data)
            except Exception as exc:  # the client went away mid-reply: end the session quietly
                why = type(exc).__name__
                log.debug("%s: send failed (%s); ending the session", self.label, why)
                self._fail(SessionClose(1001, "connection lost while sending"))

    # -- the session ---------------------------------------------------------------------

    async def _serve(self) -> None:
        state = self.state
        auth = state.ws_auth(self.ws)
        if auth == "bad":
            raise SessionClose(4401, "unauthorized: bad bearer token")
        if auth == "remote":
            raise SessionClose(4401, "unauthorized: remote connections need a server token")
        policy = state.policy
        if policy is None or not state.ready:
            raise SessionClose(1013, f"server not ready: {state.not_ready_reason}")
        # Until its hello, a connection is not a session: unless its header already carried the
        # token, it waits in the pending pool (limited per address and in total, oldest evicted
        # first) and counts against neither HT_MAX_SESSIONS nor the capacity.
        if not (auth == "ok" and state.has_token):
            state.pending.enter(self, self.peer)

        msg = await self._receive(self.settings.hello_timeout_s, "no hello message in time")
        if msg["type"] != "hello":
            raise SessionClose(4409, f"the first message must be 'hello', got {shown(msg['type'])}")
        if auth == "need_hello":
            token = msg.get("token")
            if not isinstance(token, str) or not state.token_ok(token):
                raise SessionClose(4401, "unauthorized: missing or bad token in hello")
        state.pending.leave(self)
        try:
            hello = parse_hello(msg, policy.default_h, policy.horizon)
        except InputError as exc:
            raise _input_close(exc) from None
        if state.sessions >= self.settings.max_sessions:
            self.metrics.refused_total.labels(reason="max_sessions").inc()
            raise SessionClose(
                1013, f"too many sessions ({self.settings.max_sessions}); try again later"
            )
        demand = state.capacity.demand(hello.camera_rate_hz, hello.h)
        refusal = state.capacity.admit(self.conn_id, demand)
        if refusal is not None:
            self.metrics.refused_total.labels(reason="capacity").inc()
            raise SessionClose(1013, refusal)
        self._admitted = True
        state.sessions += 1
        self.metrics.sessions.inc()
        self.metrics.capacity_load.set(state.capacity.load)
        state.keep_warm.acquire()
        self._counted = True
        self.session = StreamSession(
            policy,
            hello,
            self.settings.image_limits,
            audio_history_s=self.settings.audio_history_s,
            frame_skip=self.settings.frame_skip,
            metrics=self.metrics,
        )
        state.capacity.attach(self.conn_id, self.session)  # its counters refine admission
        log.info(
            "session %s opened (robot %s, %d ch %d Hz %s, camera %.1f Hz, mode %s, "
            "mic latency %.4f s)",
            self.session.id,
            hello.robot_id,
            hello.channels,
            hello.rate_hz,
            hello.dtype,
            hello.camera_rate_hz,
            hello.mode,
            hello.mic_latency_s,
        )
        welcome = contract.Welcome(
            protocol=PROTOCOL_VERSION,
            session_id=self.session.id,
            bundle_id=policy.bundle_id,
            default_bundle=state.default_bundle,
            variant=policy.variant,
            horizon=policy.horizon,
            h=hello.h,
            control_rate_hz=float(policy.control_rate_hz),
            frame_offsets=[int(k) for k in policy.frame_offsets],
            camera_rate_hz=float(policy.camera_rate_hz),
            mic_latency_s=hello.mic_latency_s,
            audio_window_s=state.audio_window_s,
            uses_audio=bool(policy.uses_audio),
            limits=contract.WelcomeLimits(
                max_message_bytes=self.settings.max_message_bytes,
                max_frame_pixels=self.settings.max_frame_pixels,
                max_audio_block_samples=hello.rate_hz,
            ),
            server_time=time.time(),
        )
        await self._send(welcome.model_dump())
        while True:
            msg = await self._receive(self.settings.session_idle_s, "session idle for too long")
            kind = msg["type"]
            received = time.perf_counter()
            try:
                if kind == "audio":
                    self._on_audio(msg, received)
                elif kind == "frame":
                    self._on_frame(msg)
                elif kind == "act":
                    act = validated(contract.ActMessage, msg)
                    rid, t_obs = act.request_id, act.observation_time
                    if t_obs is None:
                        t_obs = self.session.default_observation_time()
                    self.session.note_request(t_obs)
                    await self._request(_Req("act", rid, t_obs, None, received))
                elif kind == "ping":
                    pong = contract.Pong(t=msg.get("t"), server_time=time.time())
                    await self._send(pong.model_dump())
                elif kind == "bye":
                    if self._running is not None:
                        with contextlib.suppress(Exception):
                            await asyncio.wait_for(asyncio.shield(self._running), 5.0)
                    raise SessionClose(1000, "bye")
                elif kind == "hello":
                    raise SessionClose(4409, "a second 'hello' in one session")
                else:
                    raise SessionClose(4400, f"unknown message type {shown(kind)}")
            except InputError as exc:
                raise _input_close(exc) from None

    def _on_audio(self, msg: dict[str, Any], received: float) -> None:
        assert self.session is not None
        hello = self.session.hello
        m = validated(contract.AudioMessage, msg)
        first, capture_time = m.first_sample_index, m.capture_time
        if m.pcm is not None:
            samples = audio_from_pcm(m.pcm, hello.channels, hello.dtype)
        else:
            samples = check_audio_array(m.samples, hello.channels, hello.dtype, "samples")
        if samples.shape[0] == 0:
            return
        self.session.push_audio(samples, first, capture_time)
        self._audio_arrived.set()
        self._maybe_tick(received)

    def _on_frame(self, msg: dict[str, Any]) -> None:
        assert self.session is not None
        m = validated(contract.FrameMessage, msg)
        capture_time = m.capture_time
        raw = m.jpeg if m.jpeg is not None else m.image
        try:
            self.session.add_frame(raw, capture_time)
        except InputError as exc:
            raise InputError(
                f"frame at capture_time {capture_time:.6f}", str(exc), exc.status, exc.code
            ) from None
        if self._encoding is None or self._encoding.done():
            self._encoding = asyncio.ensure_future(self._encode_frames())
        if not self.session.policy.uses_audio:  # vision-only: frames drive the ticks
            self._maybe_tick(time.perf_counter())

    def _maybe_tick(self, received: float) -> None:
        assert self.session is not None
        due = self.session.due_tick()
        if due is not None:
            k, t, passed_over = due
            self._skipped_ticks += passed_over
            # a tick is started from the receive loop; _request never blocks on inference
            task = asyncio.ensure_future(self._request(_Req("tick", None, t, k, received)))
            task.add_done_callback(_log_task_error)

    async def _encode_frames(self) -> None:
        """Encode new frames in the background so a chunk request finds them cached."""
        assert self.session is not None
        batch = batching.for_state(self.state)
        while self.session.has_unencoded():
            try:
                if batch.enabled:
                    await self.state.pool.run_batched(
                        "frames", batch.frames, (self.session, MAX_FRAMES_PER_JOB), priority=1
                    )
                else:
                    await self.state.pool.run(
                        "frames", self.session.encode_pending, MAX_FRAMES_PER_JOB, priority=1
                    )
            except PoolBusy:
                return  # the chunk computation will encode what it needs
            except Exception:
                log.exception("%s: background frame encoding failed", self.label)
                return
            bad = [f for f in self.session.frames if f.error]
            if bad:
                self._fail(
                    SessionClose(4400, f"bad frame at capture_time {bad[0].t:.6f}: {bad[0].error}")
                )
                return

    async def _request(self, req: _Req) -> None:
        assert self.session is not None
        why = self.session.ready_for()
        if why is not None:
            if req.kind == "act":
                await self._send(
                    _error(
                        why,
                        "no frame received yet" if why == "no_frames" else "no audio received yet",
                        req.request_id,
                    )
                )
            return
        if self._running is not None and not self._running.done():
            old = self._pending
            self._pending = req
            if old is not None:
                if old.kind == "act":
                    await self._send(
                        _error(
                            "superseded",
                            "a newer act request replaced this one before it started",
                            old.request_id,
                        )
                    )
                else:
                    self._skipped_ticks += 1
            return
        self._running = asyncio.ensure_future(self._compute_loop(req))

    async def _compute_loop(self, req: _Req | None) -> None:
        assert self.session is not None
        batch = batching.for_state(self.state)
        while req is not None:
            started = time.perf_counter()
            waited = await self._wait_for_audio(req.observation_time)
            try:
                if batch.enabled:  # with other sessions' chunks waiting at the same moment
                    res = await self.state.pool.run_batched(
                        req.kind, batch.chunks, (self.session, req.observation_time)
                    )
                else:
                    res = await self.state.pool.run(
                        req.kind, self.session.compute, req.observation_time
                    )
            except PoolBusy as exc:
                await self._send(_error("busy", str(exc), req.request_id))
            except InputError as exc:
                self._fail(SessionClose(4400, str(exc)))
                return
            except Exception as exc:
                log.exception("%s: inference failed", self.label)
                self.metrics.errors_total.labels(kind="inference").inc()
                await self._send(
                    _error(
                        "inference_failed",
                        f"inference failed ({type(exc).__name__}); see the server log",
                        req.request_id,
                    )
                )
            else:
                res.value.timings["audio_wait_ms"] = waited * 1e3
                try:
                    await self._send_chunk(req, res, started)
                except ValidationError:  # e.g. NaN actions: never sent as a chunk
                    log.exception("%s: the computed chunk breaks the contract", self.label)
                    self.metrics.errors_total.labels(kind="inference").inc()
                    await self._send(
                        _error(
                            "inference_failed",
                            "inference gave an invalid chunk; see the server log",
                            req.request_id,
                        )
                    )
            req, self._pending = self._pending, None

    async def _wait_for_audio(self, observation_time: float) -> float:
        """Wait (at most ``HT_AUDIO_WAIT_S``) until the audio the observation's window ends at
        has arrived: with a mic latency, or an act sent right after its frame, it is still on
        its way. Returns the seconds waited. Past the deadline the computation goes ahead and
        the window is clamped to the newest audio (the chunk reports both ends)."""
        assert self.session is not None
        wanted = self.session.wanted_audio_end(observation_time)
        if wanted is None:
            return 0.0
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        deadline = t0 + self.settings.audio_wait_s
        while (self.session.next_sample or 0) < wanted:
            left = deadline - loop.time()
            if left <= 0:
                break
            self._audio_arrived.clear()
            try:
                await asyncio.wait_for(self._audio_arrived.wait(), left)
            except TimeoutError:
                break
        return loop.time() - t0

    async def _send_chunk(self, req: _Req, res: Any, started: float) -> None:
        assert self.session is not None
        out = res.value
        p = self.session.policy
        timings = dict(out.timings)
        timings["wait_ms"] = (started - req.received) * 1e3
        timings["queue_ms"] = res.queue_s * 1e3
        timings["compute_ms"] = res.compute_s * 1e3
        self.metrics.frames_cache_hits_total.inc(int(timings.get("frames_cached", 0)))
        skipped, self._skipped_ticks = self._skipped_ticks, 0
        chunk = contract.Chunk(
            request_id=req.request_id,
            tick=req.tick,
            observation_time=float(req.observation_time),
            actions=np.asarray(out.actions, dtype=np.float32),
            horizon=p.horizon,
            h=self.session.hello.h,
            control_dt_s=1.0 / p.control_rate_hz,
            audio_end_sample=_int_or_none(out.audio_end_sample),
            audio_end_time=_float_or_none(out.audio_end_time),
            audio_wanted_end_sample=_int_or_none(out.audio_wanted_end_sample),
            audio_real_fraction=float(out.audio_real_fraction),
            audio_gap_fraction=float(out.audio_gap_fraction),
            frame_times=[float(t) for t in out.frame_times],
            skipped_ticks=skipped,
            timings={k: float(v) for k, v in timings.items()},
        )
        chunk.timings["total_ms"] = (time.perf_counter() - req.received) * 1e3
        chunk.server_time = time.time()
        msg = chunk.model_dump()
        await self._send(msg)
        self.metrics.request_seconds.labels(endpoint=f"ws_{req.kind}").observe(
            time.perf_counter() - req.received
        )


router = APIRouter(tags=["stream"])


@router.websocket("/v1/stream")
async def stream(ws: WebSocket, state: State) -> None:
    """One streaming session per connection (docs/protocol.md §5); the token is checked in the
    session (header or hello), so the close code can say why."""
    await StreamHandler(ws, state).run()


def _int_or_none(v: Any) -> int | None:
    return None if v is None else int(v)


def _float_or_none(v: Any) -> float | None:
    return None if v is None else float(v)


def _error(code: str, message: str, request_id: Any) -> dict[str, Any]:
    """A non-fatal ``error`` message (the contract's ``ErrorMessage``)."""
    return contract.ErrorMessage(code=code, message=message, request_id=request_id).model_dump()


def _log_task_error(task: asyncio.Future[Any]) -> None:
    if task.cancelled():
        return
    exc = task.exception()
    if exc is not None and not isinstance(exc, (SessionClose, _Disconnected)):
        log.error("stream task failed: %r", exc)
