"""Admission control: how many robots the server can serve within the control budget.

The unit is *worker-seconds per second*: the inference pool has ``HT_INFER_WORKERS`` workers, so
it can do at most that many seconds of model work per second, and a session that needs more
than is left cannot be served without slowing every robot down (docs/serving.md, *Capacity*).

At start-up, after the warm-up, the server times one of each job a streaming session causes, on
the loaded bundle, in the process that will serve it (a low percentile of a few runs):

- per camera frame: decode and preprocess a 640 x 480 JPEG, and one vision-encoder pass;
- per chunk: the spectrogram window, one audio-encoder pass and the fusion head;
- with cross-session batching (``HT_BATCH``), the three encoder and head calls again with 2, 4,
  ... up to ``HT_BATCH_MAX`` rows (ht_service/server/batching.py), so the cost of a row in a
  batched call is measured, not assumed.

A session's demand follows from its ``hello``: ``camera_rate_hz x encoded share x frame cost +
chunk rate x chunk cost``, with the chunk rate ``control_rate_hz / h`` (the tick rate in tick
mode, the rate a robot that re-plans every ``h`` steps asks at in request mode) and the encoder
costs those of a row in a call of the *expected batch size*:

- **encoded share** (``HT_FRAME_SKIP``, ht_service/server/session.py): the share of the camera's
  frames some chunk selects, predicted from the bundle's frame offsets, the camera rate and
  ``h`` (:func:`encoded_fraction`, training's selection rule over a steady stream); once a
  session has run a while, its own count (``frames_encoded / frames_received``) where that is
  higher (an irregular request cadence, frame lags). Never below the prediction: a server
  that falls behind leaves frames unencoded too, and that must not read as cheap.
- **expected batch size**: how many rows the admitted sessions' encoder calls held on average
  (the sessions count the rows of every call they were in), at most ``HT_BATCH_MAX``; one
  before two sessions have shared a call, and one without batching. A measured mean, not the
  number of sessions: robots whose frames arrive at different moments share fewer calls.

The budget is ``workers x UTILISATION``: queueing delay grows without bound as a pool
approaches full use, so a fifth is kept free. ``HT_CAPACITY=R`` replaces the measurement: the
budget is then R sessions at the bundle's own rates. A session is admitted when the admitted
sessions' demand and its own, all at the batch size expected then, fit the budget; the first
session is always admitted (a server that cannot serve one robot in budget still serves one, as
well as it can). ``HT_ADMISSION=0`` admits everything (and still reports).
"""

from __future__ import annotations

import functools
import threading
import time
import weakref
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ht_service.imaging import ImageLimits, decode_limited, encode_jpeg
from ht_service.runtime import frame_indices
from ht_service.server.batching import rows_per_call

__all__ = ["UTILISATION", "Capacity", "Demand", "JobCosts", "encoded_fraction", "measure_costs"]

UTILISATION = 0.8
_REFERENCE_FRAME = (480, 640)
#: A session's own encoded share counts once it has received this many frames (before, the
#: prediction alone: the first frames are all encoded while the cadence is learnt).
MEASURE_AFTER_FRAMES = 60


@dataclass(frozen=True)
class JobCosts:
    """Seconds of one worker per job, measured on the loaded bundle.

    ``batched`` holds, per measured call size ``rows`` > 1, the seconds of one vision-encoder,
    audio-encoder and fusion-head call of that many rows: ``(rows, vision_s, audio_s, head_s)``.
    ``frame_offsets`` and ``frame_rate_hz`` are the bundle's (for :func:`encoded_fraction`)."""

    frame_decode_s: float
    vision_s: float
    frontend_s: float
    audio_s: float
    head_s: float
    batched: tuple[tuple[int, float, float, float], ...] = ()
    frame_offsets: tuple[int, ...] = (0,)
    frame_rate_hz: float = 30.0

    @property
    def frame_s(self) -> float:
        return self.frame_decode_s + self.vision_s

    @property
    def chunk_s(self) -> float:
        return self.frontend_s + self.audio_s + self.head_s

    @property
    def max_rows(self) -> int:
        """The largest call size measured (1: batching was not measured)."""
        return max([1] + [r for r, *_ in self.batched])

    def per_row(self, rows: float) -> tuple[float, float, float]:
        """Seconds per row of the vision encoder, audio encoder and head in a call of ``rows``
        rows (a mean may be fractional): the per-call time interpolated linearly between the
        measured call sizes, divided by ``rows``; past the largest size measured, its per-row
        cost."""
        sizes = [(1, self.vision_s, self.audio_s, self.head_s), *sorted(self.batched)]
        b = float(min(max(rows, 1.0), sizes[-1][0]))
        xs = np.array([s[0] for s in sizes], dtype=np.float64)
        return tuple(  # type: ignore[return-value]
            float(np.interp(b, xs, [s[k] for s in sizes])) / b for k in (1, 2, 3)
        )

    def frame_cost(self, rows: float = 1.0) -> float:
        """One camera frame decoded and encoded, in a vision call of ``rows`` rows."""
        return self.frame_decode_s + self.per_row(rows)[0]

    def chunk_cost(self, rows: float = 1.0) -> float:
        """One chunk's spectrogram window, audio encoder row and head row, ``rows`` a call."""
        _, audio, head = self.per_row(rows)
        return self.frontend_s + audio + head

    def as_ms(self) -> dict[str, float]:
        """The one-row job costs in ms."""
        keys = ("frame_decode_s", "vision_s", "frontend_s", "audio_s", "head_s")
        return {k: round(getattr(self, k) * 1e3, 3) for k in keys}

    def batched_per_row_ms(self) -> dict[str, dict[str, float]]:
        """Per measured call size, ms per row of each encoder and the head."""
        return {
            str(r): {
                "vision_s": round(v / r * 1e3, 3),
                "audio_s": round(a / r * 1e3, 3),
                "head_s": round(h / r * 1e3, 3),
            }
            for r, v, a, h in sorted(self.batched)
        }


def encoded_fraction(
    frame_offsets: Any,
    frame_rate_hz: float,
    camera_rate_hz: float,
    control_rate_hz: float,
    h: int,
) -> float:
    """The share of a steady camera stream's frames that chunks every ``h`` control steps select
    (training's rule, :func:`ht_service.runtime.frame_indices`): the frames frame skipping
    (``HT_FRAME_SKIP``) encodes. The largest share over four chunk phases within a frame."""
    return _encoded_fraction(
        tuple(int(o) for o in frame_offsets),
        float(frame_rate_hz),
        float(camera_rate_hz),
        float(control_rate_hz),
        max(1, int(h)),
    )


@functools.lru_cache(maxsize=256)  # a server sees few (camera rate, h) pairs, one per hello
def _encoded_fraction(
    frame_offsets: tuple[int, ...],
    frame_rate_hz: float,
    camera_rate_hz: float,
    control_rate_hz: float,
    h: int,
) -> float:
    cam = float(camera_rate_hz)
    period = max(1, int(h)) / float(control_rate_hz)
    span = max(abs(int(o)) for o in frame_offsets) / float(frame_rate_hz)
    n_frames = int(np.ceil((span + 64 * period) * cam)) + 1
    times = np.arange(n_frames, dtype=np.float64) / cam
    # steady state: a frame in the window can be selected by chunks up to ``span`` later
    lo, hi = span + period, times[-1] - span - period
    window = (times >= lo) & (times <= hi)
    best = 0.0
    for phase in (0.0, 0.25, 0.5, 0.75):
        obs = np.arange(span + phase / cam, times[-1], period)
        _, idx = frame_indices(times, obs, list(frame_offsets), frame_rate_hz)
        chosen = np.zeros(n_frames, bool)
        chosen[np.unique(idx)] = True
        best = max(best, float(chosen[window].sum()) / max(1, int(window.sum())))
    return min(1.0, best)


def _typical_s(fn: Any, reps: int) -> float:
    """The 25th percentile of ``reps`` timed runs: the cost on this machine as it is, without
    the odd run that another process's burst made slow (start-up is a busy moment)."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.percentile(times, 25))


def _batch_sizes(max_rows: int) -> list[int]:
    """The call sizes measured beyond one row: 2, 4, 8, ... below ``max_rows``, and it."""
    sizes, r = [], 2
    while r < max_rows:
        sizes.append(r)
        r *= 2
    return sizes + ([int(max_rows)] if max_rows > 1 else [])


def measure_costs(policy: Any, reps: int = 9, max_rows: int = 1) -> JobCosts:
    """Time each job kind on ``policy`` (a warmed-up ``BundlePolicy``); with ``max_rows`` > 1
    (``HT_BATCH_MAX`` with batching on) also calls of 2, 4, ... ``max_rows`` rows, each graph
    at most the rows a call of it may hold (:func:`ht_service.server.batching.rows_per_call`)."""
    h, w = _REFERENCE_FRAME
    # gradients with some texture: a JPEG of a camera frame's size (~20 KB), not a flat one
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([(xx * 255) // w, (yy * 255) // h, ((xx ^ yy) & 0xFF)], axis=-1)
    jpeg = encode_jpeg(rgb.astype(np.uint8))
    limits = ImageLimits()
    decode = _typical_s(lambda: policy.preprocess_frames([decode_limited(jpeg, limits)]), reps)
    crop = int(policy.manifest["image"]["crop"])
    n_off = len(policy.frame_offsets)

    def vision_call(rows: int) -> float:
        x = np.zeros((rows, 3, crop, crop), np.float32)
        return _typical_s(lambda: policy.embed_frames(x), reps if rows == 1 else max(3, reps // 2))

    spec = None
    if policy.uses_audio:
        shape = policy.manifest["graphs"]["audio"]["inputs"][0]["shape"]
        spec = np.zeros((1, 1, int(shape[2]), int(shape[3])), np.float32)
    frames1 = policy.embed_frames(np.zeros((n_off, 3, crop, crop), np.float32))
    audio1 = None if spec is None else policy.embed_audio(spec)

    def audio_call(rows: int) -> float:
        if spec is None:
            return 0.0
        x = np.repeat(spec, rows, axis=0)
        return _typical_s(lambda: policy.embed_audio(x), reps if rows == 1 else max(3, reps // 2))

    def head_call(rows: int) -> float:
        f = np.repeat(frames1[None], rows, axis=0)
        a = None if audio1 is None else np.repeat(audio1, rows, axis=0)
        return _typical_s(lambda: policy.head(f, a), reps if rows == 1 else max(3, reps // 2))

    def call_at(role: str, rows: int, one: float, timer: Any) -> float:
        # a graph that runs one row per call (dynamic int8) costs ``rows`` single calls
        per_call = rows_per_call(policy, role, rows) or rows
        return one * rows if per_call == 1 else timer(rows)

    vision = vision_call(1)
    audio_s = audio_call(1)
    head = head_call(1)
    frontend = 0.0
    if policy.uses_audio:
        from ht_service.frontend import StreamingFrontend

        fr = StreamingFrontend(policy.frontend_config, 4, 32000, dtype="int16")
        fr.push(np.zeros((64000, 4), np.int16), first_sample_index=0, capture_time=0.0)
        frontend = _typical_s(fr.window, reps)
    batched = tuple(
        (
            r,
            call_at("vision", r, vision, vision_call),
            call_at("audio", r, audio_s, audio_call),
            call_at("fusion", r, head, head_call),
        )
        for r in _batch_sizes(int(max_rows))
    )
    return JobCosts(
        decode,
        vision,
        frontend,
        audio_s,
        head,
        batched=batched,
        frame_offsets=tuple(int(o) for o in policy.frame_offsets),
        frame_rate_hz=float(policy.camera_rate_hz),
    )


@dataclass(frozen=True)
class Demand:
    """What one session asks of the server, from its ``hello``: camera frames per second,
    the share of them encoded (predicted), and chunks per second. Its cost in worker-seconds
    per second depends on the batch size (:meth:`Capacity.cost`)."""

    camera_rate_hz: float
    h: int
    encoded_fraction: float
    chunks_per_s: float

    @property
    def frames_per_s(self) -> float:
        """Frames decoded and encoded per second."""
        return self.camera_rate_hz * self.encoded_fraction


@dataclass
class _Admitted:
    demand: Demand
    session: Any = None  # weakref to the StreamSession, once attached


class Capacity:
    """The budget, the admitted sessions' demands, and the admission decision (thread-safe)."""

    def __init__(
        self,
        workers: int,
        costs: JobCosts,
        camera_rate_hz: float,
        control_rate_hz: float,
        default_h: int,
        configured_sessions: float | None = None,
        enabled: bool = True,
        *,
        frame_skip: bool = False,
    ) -> None:
        self.workers = int(workers)
        self.costs = costs
        self.camera_rate_hz = float(camera_rate_hz)
        self.control_rate_hz = float(control_rate_hz)
        self.default_h = int(default_h)
        self.enabled = bool(enabled)
        self.frame_skip = bool(frame_skip)
        self.max_rows = costs.max_rows  # 1: batching off (or not measured)
        self.configured = configured_sessions is not None
        self._lock = threading.Lock()
        self._admitted: dict[str, _Admitted] = {}
        self.refused = 0
        if configured_sessions is not None:
            self.budget = float(configured_sessions) * self.cost(self.default_demand, 1.0)
        else:
            self.budget = self.workers * UTILISATION

    # -- the model --------------------------------------------------------------------------

    def demand(self, camera_rate_hz: float, h: int) -> Demand:
        """What one session at this camera rate and ``h`` asks (from its hello)."""
        h = max(1, int(h))
        share = 1.0
        if self.frame_skip:
            c = self.costs
            share = encoded_fraction(
                c.frame_offsets, c.frame_rate_hz, camera_rate_hz, self.control_rate_hz, h
            )
        return Demand(float(camera_rate_hz), h, share, self.control_rate_hz / h)

    @property
    def default_demand(self) -> Demand:
        return self.demand(self.camera_rate_hz, self.default_h)

    def cost(self, demand: Demand, rows: float) -> float:
        """Worker-seconds per second of ``demand`` with encoder calls of ``rows`` rows."""
        return demand.frames_per_s * self.costs.frame_cost(rows) + (
            demand.chunks_per_s * self.costs.chunk_cost(rows)
        )

    def _measured(self, a: _Admitted) -> Demand:
        """``a``'s demand with its own encoded share where that is higher than predicted."""
        s = a.session() if a.session is not None else None
        if s is None or not self.frame_skip:
            return a.demand
        received = int(getattr(s, "frames_received", 0))
        if received < MEASURE_AFTER_FRAMES:
            return a.demand
        share = min(1.0, int(getattr(s, "frames_encoded", 0)) / received)
        if share <= a.demand.encoded_fraction:
            return a.demand
        return replace(a.demand, encoded_fraction=share)

    def _expected_rows(self) -> float:
        """The mean rows of the encoder calls the admitted sessions were in (vision and audio
        together), at most ``max_rows``; 1 without batching, before any call was shared, and
        with ``HT_CAPACITY`` (R sessions means R, however their calls are batched)."""
        if self.max_rows <= 1 or self.configured:
            return 1.0
        rows = calls = 0
        for a in self._admitted.values():
            s = a.session() if a.session is not None else None
            if s is None:
                continue
            rows += int(getattr(s, "vision_call_rows", 0)) + int(getattr(s, "audio_call_rows", 0))
            calls += int(getattr(s, "vision_calls", 0)) + int(getattr(s, "audio_calls", 0))
        if calls == 0:
            return 1.0
        return float(min(self.max_rows, max(1.0, rows / calls)))

    def _load(self, extra: Demand | None = None) -> tuple[float, float]:
        """(worker-seconds per second of the admitted sessions, plus ``extra``; the rows per
        call this assumes). Called with the lock held."""
        rows = self._expected_rows()
        demands = [self._measured(a) for a in self._admitted.values()]
        if extra is not None:
            demands.append(extra)
        return float(sum(self.cost(d, rows) for d in demands)), rows

    def _sessions_fit(self, demand: Demand, rows: float) -> int:
        d = self.cost(demand, rows)
        return max(1, int(self.budget / d + 1e-9)) if d > 0 else 1 << 30

    @property
    def sessions_at_default_rates(self) -> int:
        """How many sessions at the bundle's own rates fit the budget (at least 1), at the
        batch size the admitted sessions' calls show now (one before any was shared)."""
        with self._lock:
            rows = self._expected_rows()
        return self._sessions_fit(self.default_demand, rows)

    @property
    def load(self) -> float:
        with self._lock:
            return self._load()[0]

    # -- admission --------------------------------------------------------------------------

    def admit(self, key: str, demand: Demand) -> str | None:
        """Admit ``key`` with ``demand`` (:meth:`demand`); None when admitted, else the reason
        it was not."""
        with self._lock:
            before, _ = self._load()
            after, rows = self._load(demand)
            if self.enabled and self._admitted and after > self.budget + 1e-12:
                self.refused += 1
                need = after - before
                return (
                    f"server at capacity: {len(self._admitted)} session(s) use "
                    f"{before / self.budget:.0%} of its compute budget and this one needs "
                    f"{need / self.budget:.0%} more (encoder calls of {rows:.1f} row(s) on "
                    "average); try again later"
                )
            self._admitted[key] = _Admitted(demand)
            return None

    def attach(self, key: str, session: Any) -> None:
        """The admitted ``key``'s StreamSession: its counters refine the estimate (its encoded
        share of frames, the rows of the encoder calls it is in). Held weakly."""
        with self._lock:
            a = self._admitted.get(key)
            if a is not None:
                a.session = weakref.ref(session)

    def release(self, key: str) -> None:
        with self._lock:
            self._admitted.pop(key, None)

    def snapshot(self) -> dict[str, Any]:
        """What /readyz and /metrics report."""
        with self._lock:
            load, rows = self._load()
            measured = [
                self._measured(a).encoded_fraction
                for a in self._admitted.values()
                if a.session is not None
            ]
        default = self.default_demand
        return {
            "admission": "on" if self.enabled else "off",
            "source": "configured (HT_CAPACITY)" if self.configured else "measured at start-up",
            "sessions_at_default_rates": self._sessions_fit(default, rows),
            "sessions_at_default_rates_full_batches": self._sessions_fit(
                default, float(self.max_rows)
            ),
            "budget_worker_s_per_s": round(self.budget, 4),
            "load_worker_s_per_s": round(load, 4),
            "load_fraction": round(load / self.budget, 4) if self.budget > 0 else None,
            "session_demand_worker_s_per_s": round(self.cost(default, rows), 5),
            "default_rates": {
                "camera_rate_hz": self.camera_rate_hz,
                "chunks_per_s": default.chunks_per_s,
            },
            "frame_skip": {
                "on": self.frame_skip,
                "encoded_fraction_at_default_rates": round(default.encoded_fraction, 4),
                "encoded_fraction_sessions": [round(f, 4) for f in measured],
            },
            "batching": {
                "max_rows": self.max_rows,
                "expected_rows_per_call": round(rows, 3),
                "per_row_ms_at_rows": self.costs.batched_per_row_ms(),
            },
            "workers": self.workers,
            "job_costs_ms": self.costs.as_ms(),
            "refused_total": self.refused,
        }
