"""Per-robot streaming state: a streaming audio frontend and a cache of frame embeddings.

Thread model: messages are applied on the event loop (cheap: validation, appending); the heavy
work (JPEG decode, vision encoder, spectrogram window, audio encoder, fusion head) runs in the
inference pool. ``self._lock`` guards the frontend and the frame list between the two; each frame
is decoded and encoded exactly once, by whichever job claims it first.

Frames no future chunk can select are not encoded at all (``frame_skip``): the session predicts
the observation times of its coming chunks (tick mode: the tick clock; request mode: a steady
request cadence) and background encoding takes only the frames those observations select under
training's rule (:func:`ht_service.runtime.frame_indices`). A wrong prediction costs latency,
never correctness: a chunk encodes whatever it selects that is not cached yet.
"""

from __future__ import annotations

import collections
import itertools
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ht_service.imaging import ImageLimits
from ht_service.runtime import BundlePolicy, frame_indices
from ht_service.server.inputs import InputError, check_image, decode_image

__all__ = ["ChunkPlan", "FrameEntry", "Hello", "StreamSession", "TickResult"]

_session_ids = itertools.count(1)
#: A capture time that moves further than this past the next tick (or back) re-anchors the tick
#: clock instead of counting millions of ticks as due (see StreamSession.due_tick).
MAX_TICK_JUMP_S = 2.0
#: Request mode: the last this many ``act`` times set the predicted cadence (frame skipping).
REQUEST_HISTORY = 4
#: Request mode: intervals that differ from their mean by more than this share of a camera
#: frame period are not a cadence; every frame is then encoded.
REQUEST_JITTER_FRAMES = 0.25
#: Frame skipping: the last this many chunks give the frame lags a coming chunk may see.
LAG_HISTORY = 8


@dataclass
class Hello:
    channels: int
    rate_hz: int
    dtype: str
    camera_rate_hz: float
    mode: str
    h: int
    channel_mask: list[bool] | None
    robot_id: str | None
    mic_latency_s: float = 0.0  # the client's calibration: sound at t is captured at t + this


@dataclass(eq=False)
class FrameEntry:
    seq: int
    t: float
    raw: Any  # JPEG bytes or an RGB uint8 array, dropped once encoded
    emb: np.ndarray | None = None
    error: str | None = None
    claimed: bool = False
    done: threading.Event = field(default_factory=threading.Event)


@dataclass
class TickResult:
    actions: np.ndarray
    audio_end_sample: int | None
    audio_end_time: float | None
    audio_real_fraction: float
    frame_times: list[float]
    timings: dict[str, float]
    # where training ends the window for this observation; differs from audio_end_sample only
    # when that audio had not arrived (or was no longer retained) and the end was clamped
    audio_wanted_end_sample: int | None = None
    # share of the window that is missing input: dropped samples (counter jumps) plus audio
    # that should end the window but has not arrived; the zero fill before the stream began is
    # not missing input (training sees it too at an episode's start)
    audio_gap_fraction: float = 0.0


@dataclass(eq=False)
class ChunkPlan:
    """One chunk between its phases: what :meth:`StreamSession.plan_chunk` selected (frames,
    audio window) and what the encoders and the head then fill in. The phases are separate so
    chunks of several sessions can share encoder and head calls (ht_service.server.batching)."""

    session: StreamSession
    observation_time: float
    chosen: list[FrameEntry]  # one per frame offset, oldest first
    unique: list[FrameEntry]
    spec: np.ndarray | None  # (1, T, F) spectrogram window, None for a vision-only bundle
    end_sample: int | None
    wanted: int | None
    audio_end_time: float | None
    real_fraction: float
    gap_fraction: float
    select_ms: float
    frontend_ms: float
    mine: list[FrameEntry] = field(default_factory=list)  # frames this chunk encodes itself
    audio_emb: np.ndarray | None = None  # (1, E)


class StreamSession:
    """One WebSocket session's model-side state (see docs/protocol.md §5)."""

    def __init__(
        self,
        policy: BundlePolicy,
        hello: Hello,
        max_pixels: int | ImageLimits,  # a pixel limit, or the full frame limits
        audio_history_s: float = 0.5,
        *,
        frame_skip: bool = True,
        metrics: Any = None,  # ht_service.server.metrics.Metrics, for the encoder counters
    ) -> None:
        self.id = f"s{next(_session_ids)}-{int(time.time() * 1000) % 100000:05d}"
        self.policy = policy
        self.hello = hello
        self.max_pixels = max_pixels
        self._lock = threading.Lock()
        self.frames: list[FrameEntry] = []
        self._first_frame: FrameEntry | None = None
        self._seq = itertools.count()
        offsets = policy.frame_offsets
        self.retention_s = (max(abs(o) for o in offsets) + 8) / min(
            hello.camera_rate_hz, policy.camera_rate_hz
        )
        self.frontend: Any = None
        if policy.uses_audio:
            from ht_service.frontend import StreamingFrontend

            self.frontend = StreamingFrontend(
                policy.frontend_config,
                hello.channels,
                hello.rate_hz,
                dtype=hello.dtype,
                channel_mask=(
                    None if hello.channel_mask is None else np.asarray(hello.channel_mask, bool)
                ),
                # windows end at a frame's time + mic latency, behind the newest audio
                history_s=audio_history_s,
            )
        self.next_sample: int | None = None
        self.audio_blocks = 0
        self.audio_end_time: float | None = None  # capture time just past the newest sample
        self.last_frame_time: float | None = None
        self.metrics = metrics
        self.frame_skip = bool(frame_skip)
        self._closed = False
        self._requests: collections.deque[float] = collections.deque(maxlen=REQUEST_HISTORY)
        # [observation time, frames at or before it that arrived after the chunk was planned,
        # final]: see _lags
        self._lag_records: collections.deque[list] = collections.deque(maxlen=LAG_HISTORY)
        # counters (stats()); frames_encoded counts vision-encoder rows of this session's frames
        self.frames_received = 0
        self.frames_encoded = 0
        self.frames_encoded_in_chunks = 0  # encoded by a chunk itself, not ahead of it
        self.frames_skipped = 0  # left the buffer never encoded: no chunk selected them
        self.frames_cached = 0
        self.chunks = 0
        self.vision_calls = 0  # encoder runs that held this session's rows
        self.vision_shared_calls = 0  # ... together with other sessions' rows
        self.audio_calls = 0
        self.audio_shared_calls = 0
        # rows of all the calls above, summed (their mean batch size: server/capacity.py)
        self.vision_call_rows = 0
        self.audio_call_rows = 0
        # tick mode
        self.tick_t0: float | None = None
        self.next_tick = 0
        self.tick_reanchored = 0  # capture-clock breaks the tick clock was re-anchored at

    # -- messages (event loop) -------------------------------------------------------------

    def push_audio(self, samples: np.ndarray, first_sample_index: int, capture_time: float) -> None:
        n = int(samples.shape[0])
        if n > self.hello.rate_hz:
            raise InputError(
                "samples", f"block of {n} samples exceeds 1 s at {self.hello.rate_hz} Hz"
            )
        if self.next_sample is not None and first_sample_index < self.next_sample:
            raise InputError(
                "first_sample_index",
                f"{first_sample_index} goes backwards (expected >= {self.next_sample})",
            )
        with self._lock:
            if self.frontend is not None:
                try:
                    self.frontend.push(
                        samples, first_sample_index=first_sample_index, capture_time=capture_time
                    )
                except (ValueError, TypeError) as exc:
                    raise InputError("audio", f"refused by the frontend: {exc}") from None
            self.next_sample = first_sample_index + n
            self.audio_blocks += 1
            self.audio_end_time = capture_time + n / self.hello.rate_hz

    def add_frame(self, raw: Any, capture_time: float) -> FrameEntry:
        if self.last_frame_time is not None and capture_time < self.last_frame_time:
            raise InputError(
                "capture_time",
                f"frame time {capture_time} goes backwards (last {self.last_frame_time})",
            )
        if isinstance(raw, np.ndarray):
            decode_image(raw, self.max_pixels, "image")  # shape and size checks
        else:
            self._check_header(raw)
        entry = FrameEntry(seq=next(self._seq), t=capture_time, raw=raw)
        with self._lock:
            self.frames.append(entry)
            self.frames_received += 1
            self._note_frame_for_lags(capture_time)
            if self._first_frame is None:
                self._first_frame = entry
            cutoff = capture_time - self.retention_s
            keep = [f for f in self.frames if f.t >= cutoff or f is self._first_frame]
            dropped = sum(1 for f in self.frames if not f.claimed) - sum(
                1 for f in keep if not f.claimed
            )
            self.frames = keep
        self._count_skipped(dropped)
        self.last_frame_time = capture_time
        return entry

    def _count_skipped(self, n: int) -> None:
        if n > 0:
            self.frames_skipped += n
            if self.metrics is not None:
                self.metrics.frames_skipped_total.inc(n)

    def close(self) -> dict[str, Any]:
        """The session ends: no background encode takes its frames any more, and those never
        claimed count as skipped (a chunk still in a worker may yet encode one of them: it
        finishes as it began); returns :meth:`stats`."""
        with self._lock:
            self._closed = True
            left = sum(1 for f in self.frames if not f.claimed)
        self._count_skipped(left)
        return self.stats()

    def stats(self) -> dict[str, Any]:
        """The session's frame and encoder counters (logged when it closes)."""
        received = self.frames_received
        return {
            "frames_received": received,
            "frames_encoded": self.frames_encoded,
            "frames_encoded_in_chunks": self.frames_encoded_in_chunks,
            "frames_skipped": self.frames_skipped,
            "frames_cached": self.frames_cached,
            "encoder_passes_saved_fraction": (self.frames_skipped / received) if received else 0.0,
            "chunks": self.chunks,
            "vision_calls": self.vision_calls,
            "vision_shared_calls": self.vision_shared_calls,
            "audio_calls": self.audio_calls,
            "audio_shared_calls": self.audio_shared_calls,
        }

    def note_request(self, observation_time: float) -> None:
        """An ``act`` asked for this observation time (request mode's cadence, frame skipping)."""
        if self._requests and observation_time <= self._requests[-1]:
            self._requests.clear()  # not moving forward: no cadence to follow
        self._requests.append(float(observation_time))

    # -- which frames a coming chunk can select ---------------------------------------------

    def _future_times(self, newest_t: float) -> np.ndarray | None:
        """The observation times of the chunks still to come, or None when they cannot be
        predicted (then every frame is needed). Tick mode: the tick clock's times from the
        newest tick given out (it may still be waiting) on. Request mode: a steady cadence of
        the last :data:`REQUEST_HISTORY` acts continued, each time widened by the cadence's
        jitter (a frame either side of a boundary counts)."""
        span = max(abs(o) for o in self.policy.frame_offsets) / self.policy.camera_rate_hz
        if self.hello.mode == "tick":
            if self.tick_t0 is None:
                return None
            period = self.hello.h / self.policy.control_rate_hz
            base = self.tick_t0 + max(0, self.next_tick - 1) * period
            tol = 0.0
        else:
            if len(self._requests) < 3:
                return None
            gaps = np.diff(np.asarray(self._requests, dtype=np.float64))
            period = float(gaps.mean())
            spread = float(np.max(np.abs(gaps - period)))
            if period <= 0 or spread > REQUEST_JITTER_FRAMES / self.hello.camera_rate_hz:
                return None
            base = self._requests[-1]
            tol = spread
        # a chunk later than this selects no frame held now (its frames are all newer)
        last = newest_t + span + 2 * period
        n = int(np.clip(np.floor((last - base) / period) + 1, 0, 4096))
        times = base + period * np.arange(n, dtype=np.float64)
        if tol > 1e-9:
            times = np.concatenate([times - tol, times, times + tol])
        return times

    def _lags(self) -> list[int]:
        """How many frames captured at or before a chunk's observation time had not arrived
        when it was planned, over the last few chunks whose count is final (a frame after
        their time has arrived): a client that sends a frame after the audio block it falls in
        makes a tick see the frame before. Empty until one chunk's count is final."""
        return sorted({int(m) for _, m, final in self._lag_records if final})

    def _note_frame_for_lags(self, t: float) -> None:
        for rec in self._lag_records:
            if not rec[2]:
                if t <= rec[0] + 1e-9:
                    rec[1] += 1
                else:
                    rec[2] = True

    def _needed(self, frames: list[FrameEntry]) -> set[int] | None:
        """ids of the frames a coming chunk can select (None: all of them). Frames still to
        arrive are assumed at the camera's nominal rate after the newest one; each predicted
        chunk's current frame is the newest at or before its time, moved back by each lag the
        recent chunks showed (:meth:`_lags`), and its offsets select as in training."""
        if not self.frame_skip or not frames:
            return None
        lags = self._lags()
        newest = frames[-1].t
        times = self._future_times(newest) if lags else None
        if times is None:
            return None
        if times.size == 0:
            return set()
        rate = self.hello.camera_rate_hz
        ahead = max(0.0, float(times.max()) - newest)
        n_future = int(min(4096, np.ceil(ahead * rate) + 1))
        ft = np.concatenate(
            [
                np.asarray([f.t for f in frames], dtype=np.float64),
                newest + np.arange(1, n_future + 1, dtype=np.float64) / rate,
            ]
        )
        full = np.clip(np.searchsorted(ft, times + 1e-9, side="right") - 1, 0, ft.size - 1)
        cur = np.unique(np.concatenate([np.clip(full - m, 0, None) for m in lags]))
        # training's rule (runtime.frame_indices) for these current frames
        offsets = np.asarray(self.policy.frame_offsets, dtype=np.float64)
        targets = ft[cur][:, None] + offsets[None, :] / self.policy.camera_rate_hz
        hi = np.clip(np.searchsorted(ft, targets), 0, ft.size - 1)
        lo = np.clip(hi - 1, 0, ft.size - 1)
        nearest = np.where(np.abs(ft[lo] - targets) <= np.abs(ft[hi] - targets), lo, hi)
        sel = np.unique(np.minimum(nearest, cur[:, None]))
        return {id(frames[i]) for i in sel[sel < len(frames)]}

    def _check_header(self, raw: Any) -> None:
        """Cheap check on the loop: a known image type of acceptable size (decode comes later)."""
        check_image(raw, self.max_pixels, "jpeg")

    def has_unencoded(self) -> bool:
        """Is there a frame a coming chunk can select that nobody has encoded or claimed?"""
        with self._lock:
            frames = list(self.frames)
            needed = self._needed(frames)
            return any(not f.claimed and (needed is None or id(f) in needed) for f in frames)

    def ready_for(self) -> str | None:
        """Why an observation cannot be computed yet (an error code), or None."""
        if not self.frames:
            return "no_frames"
        if self.frontend is not None and self.audio_blocks == 0:
            return "no_audio"
        return None

    def default_observation_time(self) -> float:
        """The newest audio sample's capture time (the last frame's for a vision-only bundle)."""
        if self.audio_end_time is not None and self.frontend is not None:
            return self.audio_end_time
        return float(self.last_frame_time or 0.0)

    def due_tick(self) -> tuple[int, float, int] | None:
        """Tick mode: the newest due tick ``(k, observation time, passed over)``, or None;
        advances the counter. ``passed over`` counts the due ticks before ``k`` that will never
        run (they belong in the next chunk's ``skipped_ticks``).

        A capture time that jumps by more than :data:`MAX_TICK_JUMP_S` past the next tick (or
        back before the last one) is a break in the client's clock, not time that passed: the
        tick clock is re-anchored there, ticks continue from the next number, and nothing is
        counted as skipped (docs/protocol.md §5.3, *Tick mode*)."""
        if self.hello.mode != "tick" or self.ready_for() is not None:
            return None
        now = self.default_observation_time()
        if self.tick_t0 is None:
            self.tick_t0 = now
        period = self.hello.h / self.policy.control_rate_hz
        k_due = int(np.floor((now - self.tick_t0) / period + 1e-9))
        jump = max(MAX_TICK_JUMP_S / period, 4.0)
        if k_due - self.next_tick > jump or k_due < self.next_tick - 1 - jump:
            self.tick_t0 = now - self.next_tick * period
            self.tick_reanchored += 1
            k_due = self.next_tick
        if k_due < self.next_tick:
            return None
        passed_over = k_due - self.next_tick
        self.next_tick = k_due + 1
        return k_due, self.tick_t0 + k_due * period, passed_over

    def _select(self, frames: list[FrameEntry], observation_time: float) -> tuple[int, list[int]]:
        """(cur, one frame index per offset), as training selects them."""
        # offsets are frames at the bundle's frame rate (as in training), not the camera's
        cur, idx = frame_indices(
            [f.t for f in frames],
            [observation_time],
            self.policy.frame_offsets,
            self.policy.camera_rate_hz,
        )
        return int(cur[0]), [int(i) for i in idx[0]]

    def wanted_audio_end(self, observation_time: float) -> int | None:
        """Capture index (exclusive) where training ends the audio window for this observation:
        ``sample_at_time(t_cur + mic_latency_s)`` on the fitted capture clock, with ``t_cur``
        the capture time of the observation's current frame. None for a vision-only bundle or
        before the first frame / audio block."""
        if self.frontend is None:
            return None
        with self._lock:
            if not self.frames or self.audio_blocks == 0:
                return None
            frames = list(self.frames)
            cur, _ = self._select(frames, observation_time)
            return self.frontend.sample_at_time(frames[cur].t + self.hello.mic_latency_s)

    # -- model work (worker threads) -------------------------------------------------------

    def _claim(self, entries: list[FrameEntry]) -> list[FrameEntry]:
        with self._lock:
            mine = [f for f in entries if not f.claimed]
            for f in mine:
                f.claimed = True
        return mine

    def prepare_images(self, entries: list[FrameEntry]) -> tuple[list[FrameEntry], list[Any]]:
        """Decode and preprocess claimed frames: ``(the frames that decoded, their images)``.
        A frame that does not decode gets its error and is done (its chunk refuses it)."""
        ok: list[FrameEntry] = []
        images = []
        for f in entries:
            try:
                rgb = decode_image(f.raw, self.max_pixels, "jpeg")
                images.append(self.policy.preprocess_frames([rgb])[0])
                ok.append(f)
            except Exception as exc:  # a frame that fails is refused by its chunk, alone
                f.error = str(exc) if isinstance(exc, (InputError, ValueError)) else repr(exc)
                f.raw = None
                f.done.set()
        return ok, images

    def take_pending(self, limit: int | None = None) -> list[FrameEntry]:
        """Claim the newest frames not claimed yet that a coming chunk can select (at most
        ``limit``): the newest is what the next chunk needs first."""
        with self._lock:
            if self._closed:
                return []
            frames = list(self.frames)
            needed = self._needed(frames)
            todo = [
                f for f in reversed(frames) if not f.claimed and (needed is None or id(f) in needed)
            ]
            mine = todo[:limit] if limit else todo
            for f in mine:
                f.claimed = True
        return mine

    def encode_pending(self, limit: int | None = None) -> int:
        """Background job: encode :meth:`take_pending`'s frames. Returns how many it encoded."""
        from ht_service.server.batching import encode_frames

        mine = self.take_pending(limit)
        encode_frames([(self, mine)], metrics=self.metrics)
        return len(mine)

    def plan_chunk(self, observation_time: float) -> ChunkPlan:
        """A chunk's first phase: select its frames and cut its audio window (no model work)."""
        t_start = time.perf_counter()
        with self._lock:
            frames = list(self.frames)
            t_obs = float(observation_time)
            self._lag_records.append([t_obs, 0, frames[-1].t > t_obs + 1e-9])
        cur, idx = self._select(frames, observation_time)
        chosen = [frames[i] for i in idx]
        unique = list({id(f): f for f in chosen}.values())
        t0 = time.perf_counter()
        spec = None
        end_sample = wanted = None
        audio_end_time = None
        real_fraction = 1.0
        gap_fraction = 0.0
        window = None
        if self.frontend is not None:
            with self._lock:
                # the window ends where training ends it: the current frame's capture time plus
                # the mic latency, on the fitted capture clock (not at the newest audio, which
                # moves with queueing); clamped to the audio held, and reported as such
                wanted = self.frontend.sample_at_time(frames[cur].t + self.hello.mic_latency_s)
                end_sample = min(
                    max(wanted, self.frontend.earliest_end_sample),
                    self.frontend.next_sample_index,
                )
                window = self.frontend.window(end_sample=end_sample)
                audio_end_time = self.frontend.time_of_sample(end_sample)
        if window is not None:
            spec = np.asarray(window.spectrogram, dtype=np.float32)[None]
            real_fraction = float(window.real_fraction)
            # Audio that should be in the window but has not arrived (blocks stopped, or lag
            # behind the frame) is as missing as a gap: the window was clamped to what is held,
            # so count the shortfall against it rather than report old audio as all real.
            window_s = float(self.policy.audio_window_s or 0.0)
            if wanted is not None and end_sample is not None and window_s > 0:
                rate = float(self.hello.rate_hz)
                short_s = max(wanted - end_sample, 0) / rate
                real_fraction = max(0.0, real_fraction * (1.0 - short_s / window_s))
                gap_s = float(window.gap_samples) / rate * (1.0 - min(short_s / window_s, 1.0))
                gap_fraction = min(1.0, (gap_s + short_s) / window_s)
        t1 = time.perf_counter()
        return ChunkPlan(
            session=self,
            observation_time=float(observation_time),
            chosen=chosen,
            unique=unique,
            spec=spec,
            end_sample=end_sample,
            wanted=wanted,
            audio_end_time=audio_end_time,
            real_fraction=real_fraction,
            gap_fraction=gap_fraction,
            select_ms=(t0 - t_start) * 1e3,
            frontend_ms=(t1 - t0) * 1e3,
        )

    def finish_chunk(
        self, plan: ChunkPlan, actions: np.ndarray, ms: dict[str, float]
    ) -> TickResult:
        """A chunk's last phase: the reply's fields from the plan and the head's actions."""
        mine_ids = {id(f) for f in plan.mine}
        cached = sum(1 for f in plan.chosen if id(f) not in mine_ids)
        self.frames_cached += cached
        self.chunks += 1
        timings = {
            "decode_ms": 0.0,
            "select_ms": plan.select_ms,
            "frontend_ms": plan.frontend_ms,
            "audio_ms": ms["audio_ms"],
            "vision_ms": ms["vision_ms"],  # encoding here, or waiting for a background encode
            "head_ms": ms["head_ms"],
            "frames_encoded": float(len(plan.mine)),
            "frames_cached": float(cached),
        }
        return TickResult(
            actions=actions,
            audio_end_sample=plan.end_sample,
            audio_end_time=plan.audio_end_time,
            audio_real_fraction=plan.real_fraction,
            audio_gap_fraction=plan.gap_fraction,
            frame_times=[f.t for f in plan.chosen],
            timings=timings,
            audio_wanted_end_sample=plan.wanted,
        )

    def compute(self, observation_time: float) -> TickResult:
        """One chunk for ``observation_time``: encode only the frames not yet cached.

        The audio side runs first: a frame that has just arrived is meanwhile being encoded by a
        background job on another worker, so the two encoders overlap instead of adding up.
        The same code serves a batch of several sessions' chunks (ht_service.server.batching).
        """
        from ht_service.server.batching import compute_chunks

        out = compute_chunks([self.plan_chunk(observation_time)], metrics=self.metrics)[0]
        if isinstance(out, BaseException):
            raise out
        return out
