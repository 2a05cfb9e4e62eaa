"""The robot side of the WebSocket protocol (docs/protocol.md §5), as a `ChunkSource`.

The control loop never waits on the network: `send_audio`, `send_frame` and `request` only queue,
`poll` only takes what has arrived. An asyncio loop in a background thread owns the socket and:

- connects with the bearer token in the upgrade request, sends `hello`, waits for `welcome`;
- names the robot in every upgrade request (`X-HT-Robot`: the robot id, or a random id fixed
  for this client's lifetime), so a load balancer in front of several replicas sends the
  session and all its reconnects to the same replica while it is up (docs/serving.md,
  *Scale-out*), and records which replica served each connection (`X-HT-Replica`);
- on any connection loss reconnects with exponential backoff (with a little jitter so a
  fleet does not reconnect in lockstep), and after every reconnect re-sends what a fresh
  session needs: the `hello`, the recent audio (the model's audio window plus a margin) and
  frames (the oldest frame offset plus a margin), then the latest unanswered `act`;
- delivers a `chunk` only when it answers the latest request: a reply to an older request is
  counted as stale and never reaches the executor; an `error` for the latest request fails it
  (`take_failed`), so the executor asks again at its next tick;
- measures each request's round trip (wall clock) and keeps the server's timings;
- treats close codes that mean "this client is wrong" (4400, 4401, 4409, 4422, 1003, 1009) as
  fatal: no reconnect loop against a server that will refuse again; `fatal_error` says why.

Times sent to the server (`capture_time`, `observation_time`) are on the capture clock, the
same clock the executor schedules with.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hashlib
import logging
import random
import re
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import ValidationError

from client import contract
from client.contract import (
    AFFINITY_HEADER,
    FATAL_CLOSE_CODES,
    MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    REPLICA_HEADER,
)
from client.executor import ActionChunk
from client.interfaces import AudioBlock, CameraFrame, SensorPacket

log = logging.getLogger(__name__)

DEFAULT_BUNDLE_FRAME_RATE_HZ = 30.0  # the paper's camera rate, which frame offsets count in
SERVER_FRAME_MARGIN = 8  # frames the server keeps beyond the oldest offset (protocol.md 5.2)
_HEADER_SAFE = re.compile(r"^[\x21-\x7e]{1,128}$")


class StreamFatalError(RuntimeError):
    """The server refused this client in a way a reconnect cannot fix."""


@dataclass
class StreamStats:
    connects: int = 0
    disconnects: int = 0
    requests: int = 0
    chunks: int = 0
    stale_replies: int = 0
    resent_messages: int = 0
    # pending requests failed at a reconnect because their observation was older than a fresh
    # session can rebuild (see StreamClient._resend)
    expired_on_reconnect: int = 0
    errors: collections.Counter = field(default_factory=collections.Counter)
    rtt_s: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    ping_rtt_s: collections.deque = field(default_factory=lambda: collections.deque(maxlen=50))
    clock_offset_s: float | None = None  # server_time - client wall time, from pings
    last_timings: dict = field(default_factory=dict)
    # the server's X-HT-Replica of each connection, newest last (None: it did not say)
    replicas: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100))

    def rtt_quantile_ms(self, q: float) -> float | None:
        if not self.rtt_s:
            return None
        return float(np.quantile(np.asarray(self.rtt_s), q) * 1e3)


@dataclass
class _Item:
    seq: int
    kind: str  # "audio" | "frame"
    time_s: float  # capture time of the item's end (audio) or the frame
    message: dict


@dataclass
class _Request:
    request_id: int
    observation_time_s: float
    sent_wall_s: float | None = None
    answered: bool = False


def _websockets_connect():
    from websockets.asyncio.client import connect

    return connect


def _close_code(exc: BaseException) -> int | None:
    rcvd = getattr(exc, "rcvd", None)
    return getattr(rcvd, "code", None)


def _refused_upgrade(exc: BaseException) -> int | None:
    """HTTP status of a refused WebSocket upgrade (401/403: the token; 404: a wrong URL)."""
    response = getattr(exc, "response", None)
    status = getattr(response, "status_code", None)
    return int(status) if status in (400, 401, 403, 404) else None


def affinity_key(robot_id: str | None) -> str:
    """The `X-HT-Robot` value: the robot id when it is a plain header token (printable ASCII, no
    spaces, at most 128 characters), else a digest of it; without an id, a random one (fixed
    for the client object's lifetime, so its reconnects keep their replica)."""
    if robot_id is None:
        return f"anon-{uuid.uuid4().hex}"
    if _HEADER_SAFE.match(robot_id):
        return robot_id
    return "sha256-" + hashlib.sha256(robot_id.encode("utf-8")).hexdigest()[:32]


def _close_reason(exc: BaseException) -> str:
    rcvd = getattr(exc, "rcvd", None)
    return str(getattr(rcvd, "reason", "") or exc)


class StreamClient:
    """One robot's streaming session, kept alive across reconnects. Thread-safe for one
    producer (the control loop); `close()` ends it."""

    def __init__(
        self,
        url: str,
        *,
        audio_rate_hz: int,
        audio_channels: int,
        audio_dtype: str,
        camera_rate_hz: float,
        token: str | None = None,
        token_in_hello: bool = False,
        channel_mask: list[bool] | None = None,
        robot_id: str | None = None,
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 2.0,
        connect_timeout_s: float = 5.0,
        history_margin_s: float = 0.5,
        keepalive_s: float = 1.0,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
        mic_latency_s: float = 0.0,
    ) -> None:
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"url must start with ws:// or wss://, got {url!r}")
        # the hello this client will send, checked with the contract the server checks it with
        try:
            contract.Hello.model_validate(
                {
                    "type": "hello",
                    "protocol": PROTOCOL_VERSION,
                    "audio_channels": int(audio_channels),
                    "audio_rate_hz": int(audio_rate_hz),
                    "audio_dtype": audio_dtype,
                    "camera_rate_hz": float(camera_rate_hz),
                    "mic_latency_s": float(mic_latency_s),
                    "channel_mask": None
                    if channel_mask is None
                    else [bool(m) for m in channel_mask],
                    "robot_id": robot_id,
                }
            )
        except ValidationError as exc:
            p = contract.problem(exc, contract.Hello)
            raise ValueError(f"{p.field} {p.message}") from None
        if not 0 < backoff_initial_s <= backoff_max_s:
            raise ValueError(
                f"need 0 < backoff_initial_s <= backoff_max_s, got {backoff_initial_s}, "
                f"{backoff_max_s}"
            )
        self.url = url
        self.token = token
        self.token_in_hello = token_in_hello
        self.audio_rate_hz = int(audio_rate_hz)
        self.audio_channels = int(audio_channels)
        self.audio_dtype = audio_dtype
        self.camera_rate_hz = float(camera_rate_hz)
        # the calibration: the server ends each audio window at frame time + this, as training
        self.mic_latency_s = float(mic_latency_s)
        self.channel_mask = None if channel_mask is None else [bool(m) for m in channel_mask]
        self.robot_id = robot_id
        self.affinity_key = affinity_key(robot_id)
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.history_margin_s = float(history_margin_s)
        if not keepalive_s > 0:
            raise ValueError(f"keepalive_s must be positive, got {keepalive_s}")
        self.keepalive_s = float(keepalive_s)
        self.max_message_bytes = int(max_message_bytes)

        self.stats = StreamStats()
        self.welcome: dict | None = None
        self.fatal_error: str | None = None
        self._lock = threading.Lock()
        self._connected = False
        self._session_up_at = 0.0  # monotonic time the current session's welcome arrived
        self._closing = False
        self._seq = 0
        self._resent_upto = 0
        # Per kind, each in send order; merged by sequence number when re-sent.
        self._history: dict[str, collections.deque[_Item]] = {
            "audio": collections.deque(),
            "frame": collections.deque(),
        }
        # Before the first welcome, keep enough for any plausible model (2 s window, 1.5 s of
        # frame offsets at 30 Hz); the welcome then sets the exact figures.
        self._audio_history_s = 2.0 + self.history_margin_s
        self._frame_history_s = 1.8 + self.history_margin_s
        # how far behind the newest frame an observation may be and still have all its frames
        # on the server (protocol.md 5.2: it keeps (max|offset| + 8) frames at the bundle rate)
        self._resend_horizon_s = SERVER_FRAME_MARGIN / DEFAULT_BUNDLE_FRAME_RATE_HZ
        self._max_block = 1 << 30
        self._latest: _Request | None = None
        self._next_id = 0
        self._replies: list[ActionChunk] = []
        self._failed: list[int] = []
        self._reply_event = threading.Event()
        self._connected_event = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._outbox: asyncio.Queue | None = None
        self._thread: threading.Thread | None = None
        self._ws = None

    # -- lifecycle ------------------------------------------------------------------------

    def start(self) -> StreamClient:
        if self._thread is not None:
            return self
        ready = threading.Event()

        def run() -> None:
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            self._loop = loop
            self._outbox = asyncio.Queue()
            ready.set()
            try:
                loop.run_until_complete(self._run())
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, name="ht-stream", daemon=True)
        self._thread.start()
        ready.wait()
        return self

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until a session is up (welcome received); False on timeout or fatal error."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.fatal_error is not None:
                return False
            if self._connected_event.wait(min(0.05, max(deadline - time.monotonic(), 0))):
                return True
        return self._connected_event.is_set()

    @property
    def connected(self) -> bool:
        return self._connected

    def close(self, timeout_s: float = 2.0) -> None:
        """Say `bye` if connected and stop reconnecting."""
        with self._lock:
            self._closing = True
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._outbox.put_nowait, None)
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> StreamClient:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- sending (control-loop thread) -------------------------------------------------------

    def send_packet(self, packet: SensorPacket) -> None:
        """Audio blocks and frames in capture-time order, each frame before the audio that
        follows it (what the server's tick mode expects; harmless in request mode)."""
        items: list[tuple[float, int, AudioBlock | CameraFrame]] = [
            (f.capture_time_s, 0, f) for f in packet.frames
        ]
        items += [(b.capture_time_s, 1, b) for b in packet.audio]
        items.sort(key=lambda it: (it[0], it[1]))
        for _, kind, item in items:
            if kind == 0:
                self.send_frame(item)
            else:
                self.send_audio(item)

    def send_audio(self, block: AudioBlock) -> None:
        samples = np.asarray(block.samples)
        if samples.ndim == 1 and self.audio_channels == 1:
            samples = samples[:, None]
        if samples.ndim != 2 or samples.shape[1] != self.audio_channels:
            raise ValueError(
                f"audio block must have shape (n, {self.audio_channels}), got {samples.shape}"
            )
        if samples.dtype != np.dtype(self.audio_dtype):
            raise TypeError(
                f"audio block dtype must be {self.audio_dtype}, got {samples.dtype} "
                "(the session declared its dtype in hello)"
            )
        n = samples.shape[0]
        if n == 0:
            return
        step = min(self._max_block, n)
        le = samples.astype(samples.dtype.newbyteorder("<"), copy=False)
        for start in range(0, n, step):
            part = le[start : start + step]
            t0 = block.capture_time_s + start / self.audio_rate_hz
            msg = {
                "type": "audio",
                "first_sample_index": int(block.first_sample_index + start),
                "capture_time": float(t0),
                "pcm": np.ascontiguousarray(part).tobytes(),
            }
            self._push("audio", t0 + len(part) / self.audio_rate_hz, msg)

    def send_frame(self, frame: CameraFrame) -> None:
        if not isinstance(frame.jpeg, (bytes, bytearray)) or not frame.jpeg:
            raise TypeError("frame.jpeg must be non-empty JPEG bytes")
        msg = {
            "type": "frame",
            "capture_time": float(frame.capture_time_s),
            "jpeg": bytes(frame.jpeg),
        }
        self._push("frame", float(frame.capture_time_s), msg)

    def request(self, observation_time_s: float) -> int:
        """Ask for a chunk for this observation time (send the sensors up to it first)."""
        with self._lock:
            self._next_id += 1
            req = _Request(self._next_id, float(observation_time_s))
            self._latest = req
            self.stats.requests += 1
            if self._connected:
                self._enqueue(("act", req))
            return req.request_id

    def ping(self) -> None:
        with self._lock:
            if self._connected:
                self._enqueue(("ping", time.time()))

    # -- receiving (control-loop thread) ------------------------------------------------------

    def poll(self) -> list[ActionChunk]:
        with self._lock:
            out, self._replies = self._replies, []
            if not self._failed:  # the event means "something to take"
                self._reply_event.clear()
        return out

    def wait(self, timeout_s: float) -> bool:
        """Until a reply (or an error for the latest request) is ready."""
        return self._reply_event.wait(timeout_s)

    def take_failed(self) -> list[int]:
        """Requests the server answered with an error since the last call."""
        with self._lock:
            out, self._failed = self._failed, []
            if not self._replies:
                self._reply_event.clear()
        return out

    # -- internals: shared state ------------------------------------------------------------

    def _enqueue(self, item: Any) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # loop shutting down
            loop.call_soon_threadsafe(self._outbox.put_nowait, item)

    def _push(self, kind: str, time_s: float, msg: dict) -> None:
        with self._lock:
            self._seq += 1
            item = _Item(self._seq, kind, time_s, msg)
            self._history[kind].append(item)
            self._trim_history(kind)
            if self._connected:
                self._enqueue(("data", item))

    def _trim_history(self, kind: str) -> None:
        hist = self._history[kind]
        keep = self._audio_history_s if kind == "audio" else self._frame_history_s
        newest = hist[-1].time_s
        while hist and hist[0].time_s < newest - keep:
            hist.popleft()
        while len(hist) > 20000:  # a stream whose clock does not advance: bound memory anyway
            hist.popleft()

    # -- internals: the connection (event-loop thread) -----------------------------------------

    async def _run(self) -> None:
        backoff = self.backoff_initial_s
        while True:
            with self._lock:
                if self._closing:
                    return
            try:
                await self._session()
                backoff = self.backoff_initial_s
            except StreamFatalError as exc:
                self.fatal_error = str(exc)
                log.error("stream: %s; not reconnecting", exc)
                return
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.warning("stream: connection lost or refused (%s: %s)", type(exc).__name__, exc)
            finally:
                # A session that stayed up at least the longest backoff was healthy: its loss
                # starts the backoff afresh (else every failover of a long-lived robot waited
                # longer, up to backoff_max_s); one that failed sooner keeps backing off.
                up_s = time.monotonic() - self._session_up_at
                if self._connected and up_s >= self.backoff_max_s:
                    backoff = self.backoff_initial_s
                self._on_disconnect()
            with self._lock:
                if self._closing:
                    return
            delay = backoff * (1.0 + 0.2 * random.random())
            backoff = min(backoff * 2.0, self.backoff_max_s)
            if await self._sleep_or_close(delay):
                return

    async def _sleep_or_close(self, delay: float) -> bool:
        """Sleep for the backoff; True when close() was called meanwhile. Anything else queued
        while disconnected is dropped: the history re-sends what a new session needs."""
        loop = asyncio.get_running_loop()
        end = loop.time() + delay
        while (remaining := end - loop.time()) > 0:
            try:
                item = await asyncio.wait_for(self._outbox.get(), timeout=remaining)
            except TimeoutError:
                return False
            if item is None:
                return True
        return False

    def _hello(self) -> dict:
        msg: dict[str, Any] = {
            "type": "hello",
            "protocol": PROTOCOL_VERSION,
            "audio_channels": self.audio_channels,
            "audio_rate_hz": self.audio_rate_hz,
            "audio_dtype": self.audio_dtype,
            "camera_rate_hz": self.camera_rate_hz,
            "mode": "request",
            "mic_latency_s": self.mic_latency_s,
        }
        if self.channel_mask is not None:
            msg["channel_mask"] = self.channel_mask
        if self.robot_id is not None:
            msg["robot_id"] = self.robot_id
        if self.token is not None and self.token_in_hello:
            msg["token"] = self.token
        return msg

    async def _session(self) -> None:
        from ht_service import wire

        connect = _websockets_connect()
        headers = {AFFINITY_HEADER: self.affinity_key}
        if self.token is not None and not self.token_in_hello:
            headers["Authorization"] = f"Bearer {self.token}"
        try:
            ws_cm = connect(
                self.url,
                additional_headers=headers,
                max_size=self.max_message_bytes,
                open_timeout=self.connect_timeout_s,
                compression=None,
                # Keepalive pings: a server that vanished without closing (power, network) is
                # noticed within a few seconds and the reconnect loop starts.
                ping_interval=self.keepalive_s,
                ping_timeout=self.keepalive_s * 2,
            )
            async with ws_cm as ws:
                self._ws = ws
                response = getattr(ws, "response", None)
                replica = None if response is None else response.headers.get(REPLICA_HEADER)
                self.stats.replicas.append(replica)
                await ws.send(wire.pack(self._hello()))
                raw = await asyncio.wait_for(ws.recv(), timeout=self.connect_timeout_s)
                if isinstance(raw, str):
                    raise StreamFatalError(f"server sent text instead of welcome: {raw[:200]!r}")
                welcome = wire.unpack(raw, max_bytes=self.max_message_bytes)
                if not isinstance(welcome, dict) or welcome.get("type") != "welcome":
                    raise StreamFatalError(f"expected welcome, got {welcome!r:.200}")
                try:
                    contract.Welcome.model_validate(welcome)
                except ValidationError as exc:
                    p = contract.problem(exc, contract.Welcome)
                    raise StreamFatalError(f"bad welcome: {p.field}: {p.message}") from None
                self._apply_welcome(welcome)
                await self._resend(ws)
                sender = asyncio.ensure_future(self._sender(ws))
                receiver = asyncio.ensure_future(self._receiver(ws))
                done, pending = await asyncio.wait(
                    {sender, receiver}, return_when=asyncio.FIRST_COMPLETED
                )
                for task in pending:
                    task.cancel()
                for task in pending:
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await task
                # Re-raise what ended the session, the receiver's first (it carries the close
                # code); reading every finished task's exception keeps asyncio from logging
                # "exception was never retrieved" when both ended together.
                errors = [t.exception() for t in (receiver, sender) if t in done]
                for exc in errors:
                    if exc is not None:
                        raise exc
        except Exception as exc:
            status = _refused_upgrade(exc)
            if status is not None:
                raise StreamFatalError(
                    f"server refused the WebSocket upgrade: HTTP {status}"
                ) from exc
            code = _close_code(exc)
            if code in FATAL_CLOSE_CODES:
                raise StreamFatalError(
                    f"server closed the session with {code}: {_close_reason(exc)}"
                ) from exc
            raise
        finally:
            self._ws = None

    def _apply_welcome(self, welcome: dict) -> None:
        window = float(welcome.get("audio_window_s") or 2.0)
        offsets = welcome.get("frame_offsets") or [-45]
        span = max(abs(int(k)) for k in offsets) + SERVER_FRAME_MARGIN
        # The offsets count frames at the bundle's frame rate (the rate it was trained at), not
        # this camera's: a 60 Hz camera still needs 1.5 s of frames for offset -45 of a 30 Hz
        # bundle. A server that does not say its rate: assume the paper's 30 Hz or this camera's,
        # whichever keeps more.
        bundle_rate = welcome.get("camera_rate_hz")
        if not isinstance(bundle_rate, (int, float)) or not bundle_rate > 0:
            bundle_rate = min(self.camera_rate_hz, DEFAULT_BUNDLE_FRAME_RATE_HZ)
        limits = welcome.get("limits") or {}
        with self._lock:
            self.welcome = welcome
            self._audio_history_s = window + self.history_margin_s
            self._frame_history_s = span / float(bundle_rate) + self.history_margin_s
            self._resend_horizon_s = SERVER_FRAME_MARGIN / float(bundle_rate)
            if limits.get("max_audio_block_samples"):
                self._max_block = int(limits["max_audio_block_samples"])
            if limits.get("max_message_bytes"):
                self.max_message_bytes = min(
                    self.max_message_bytes, int(limits["max_message_bytes"])
                )
        log.info(
            "stream: session %s, bundle %s (H=%s, h=%s, %s Hz)",
            welcome.get("session_id"),
            str(welcome.get("bundle_id"))[:12],
            welcome.get("horizon"),
            welcome.get("h"),
            welcome.get("control_rate_hz"),
        )

    async def _resend(self, ws) -> None:
        """A fresh session knows nothing: replay the recent sensor history, then the latest
        unanswered request, before any live message.

        A request whose observation is older than the newest frame by more than the frames the
        server keeps beyond the oldest offset (8 at the bundle rate) would be answered from a
        truncated window (its oldest frames and audio already dropped by the new session), so
        it is failed instead (`take_failed`, `stats.expired_on_reconnect`): the executor asks
        again at once with a fresh observation."""
        from ht_service import wire

        expired = False
        with self._lock:
            # Anything queued before this point is in the snapshot (or older than needed).
            while not self._outbox.empty():
                self._outbox.get_nowait()
            snapshot = sorted(
                [*self._history["audio"], *self._history["frame"]], key=lambda it: it.seq
            )
            self._resent_upto = self._seq
            latest = self._latest
            frames = self._history["frame"]
            if (
                latest is not None
                and not latest.answered
                and frames
                and frames[-1].time_s - latest.observation_time_s > self._resend_horizon_s
            ):
                latest.answered = True
                self.stats.expired_on_reconnect += 1
                self._failed.append(latest.request_id)
                self._reply_event.set()
                expired = True
            self._connected = True
            self._session_up_at = time.monotonic()
            self.stats.connects += 1
            reconnect = self.stats.connects > 1
        # In send order, so sample indices and frame times never go backwards.
        for item in snapshot:
            await ws.send(wire.pack(item.message))
        if reconnect:
            self.stats.resent_messages += len(snapshot)
            log.info("stream: reconnected; re-sent %d recent messages", len(snapshot))
        if expired:
            log.info(
                "stream: request %d expired during the outage (its observation is older than a "
                "new session can rebuild); failed so a fresh one is asked",
                latest.request_id,
            )
        if latest is not None and not latest.answered:
            await self._send_act(ws, latest)
        self._connected_event.set()

    async def _send_act(self, ws, req: _Request) -> None:
        from ht_service import wire

        req.sent_wall_s = time.monotonic()
        await ws.send(
            wire.pack(
                {
                    "type": "act",
                    "request_id": req.request_id,
                    "observation_time": req.observation_time_s,
                }
            )
        )

    async def _sender(self, ws) -> None:
        from ht_service import wire

        while True:
            item = await self._outbox.get()
            if item is None:
                with contextlib.suppress(Exception):
                    await ws.send(wire.pack({"type": "bye"}))
                    await asyncio.wait_for(ws.close(), timeout=1.0)
                return
            kind, payload = item
            if kind == "data":
                if payload.seq <= self._resent_upto:
                    continue
                await ws.send(wire.pack(payload.message))
            elif kind == "act":
                if payload is self._latest and not payload.answered:
                    await self._send_act(ws, payload)
            elif kind == "ping":
                await ws.send(wire.pack({"type": "ping", "t": payload}))

    async def _receiver(self, ws) -> None:
        from ht_service import wire

        async for raw in ws:
            if isinstance(raw, str):
                raise StreamFatalError(f"server sent a text frame: {raw[:200]!r}")
            msg = wire.unpack(raw, max_bytes=self.max_message_bytes)
            if not isinstance(msg, dict):
                log.warning("stream: ignoring a non-map message")
                continue
            kind = msg.get("type")
            if kind == "chunk":
                self._on_chunk(msg)
            elif kind == "error":
                await self._on_error(ws, msg)
            elif kind == "pong":
                self._on_pong(msg)
            else:
                log.debug("stream: ignoring message type %r", kind)

    def _on_chunk(self, msg: dict) -> None:
        now = time.monotonic()
        with self._lock:
            latest = self._latest
            if latest is None or msg.get("request_id") != latest.request_id or latest.answered:
                self.stats.stale_replies += 1
                return
            latest.answered = True
            try:
                m = contract.Chunk.model_validate(msg)
            except ValidationError as exc:
                # A malformed reply is the server's bug: fail the request, keep the session.
                p = contract.problem(exc, contract.Chunk)
                log.error(
                    "stream: malformed chunk for request %r: %s: %s",
                    latest.request_id,
                    p.field,
                    p.message,
                )
                self.stats.errors["bad_chunk"] += 1
                self._failed.append(latest.request_id)
                self._reply_event.set()
                return
            rtt = None if latest.sent_wall_s is None else now - latest.sent_wall_s
            timings = dict(m.timings)
            if rtt is not None:
                self.stats.rtt_s.append(rtt)
                timings["rtt_ms"] = rtt * 1e3
            self.stats.last_timings = timings
            chunk = ActionChunk(
                request_id=latest.request_id,
                observation_time_s=m.observation_time,
                actions=np.asarray(m.actions, dtype=np.float64),
                control_dt_s=m.control_dt_s,
                timings=timings,
                frame_times_s=None if m.frame_times is None else tuple(m.frame_times),
                audio_end_time_s=m.audio_end_time,
                audio_gap_fraction=m.audio_gap_fraction,
            )
            self.stats.chunks += 1
            self._replies.append(chunk)
            self._reply_event.set()

    async def _on_error(self, ws, msg: dict) -> None:
        """An error answering the latest request fails it at once (the executor asks again at
        its next tick, after more sensor data, instead of this client re-sending a request the
        server could not serve). `superseded` means a newer request is on its way: ignored."""
        code = str(msg.get("code"))
        self.stats.errors[code] += 1
        log.warning("stream: server error %s: %s", code, msg.get("message"))
        if code == "superseded":
            return
        with self._lock:
            latest = self._latest
            if latest is None or msg.get("request_id") != latest.request_id or latest.answered:
                return
            latest.answered = True
            self._failed.append(latest.request_id)
            self._reply_event.set()

    def _on_pong(self, msg: dict) -> None:
        t_sent = msg.get("t")
        if not isinstance(t_sent, (int, float)):
            return
        now = time.time()
        rtt = now - float(t_sent)
        self.stats.ping_rtt_s.append(rtt)
        server_time = msg.get("server_time")
        if isinstance(server_time, (int, float)):
            self.stats.clock_offset_s = float(server_time) - (float(t_sent) + now) / 2

    def _on_disconnect(self) -> None:
        with self._lock:
            was = self._connected
            self._connected = False
            if was:
                self.stats.disconnects += 1
        self._connected_event.clear()
