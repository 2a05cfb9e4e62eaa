"""Closed-loop rollouts for the evidence run, through the real service.

Every rollout is `ht sim eval`'s episode (`client.sim.evaluate.run_policy_episode`: streaming
client -> executor with `sync=True` -> safety layer -> simulated arm). With an added serving
latency L, the same loop runs with the streaming client wrapped (its `wrap_source` seam) in
`DelayedChunkSource`: every reply becomes visible to the executor L
seconds of *simulated* time after its request, as a slower server would make it on a robot.
The simulation still waits for the real reply (so results do not depend on this machine's
speed); the executor then drops the actions whose time has passed, which is what latency costs.

Audio controls (`audio`): "no_contact" synthesises the episode's audio with every contact term
at zero (`AudioModel.contact_scale`); "shuffled" streams, in place of the rollout's own audio,
the recorded audio of another expert episode (`DonorAudio`: same task and visual setting,
another hidden geometry), sample for sample on the rollout's own sample clock. Frames, state and
everything else are the rollout's own.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["AUDIO_CONDITIONS", "DelayedChunkSource", "DonorAudio", "rollout"]

AUDIO_CONDITIONS = ("real", "shuffled", "no_contact")


class DelayedChunkSource:
    """A `client.executor.ChunkSource` that delays every reply of `inner` by `delay_s` on
    `clock` (simulated time), measured from the request."""

    def __init__(self, inner: Any, clock: Any, delay_s: float) -> None:
        if not delay_s >= 0:
            raise ValueError(f"delay_s must be >= 0, got {delay_s!r}")
        self.inner = inner
        self.clock = clock
        self.delay_s = float(delay_s)
        self._sent: dict[Any, float] = {}
        self._pending: list[tuple[float, Any]] = []

    @property
    def connected(self) -> bool:
        return bool(getattr(self.inner, "connected", True))

    def request(self, observation_time_s: float) -> Any:
        rid = self.inner.request(observation_time_s)
        self._sent[rid] = self.clock.now()
        return rid

    def _drain(self) -> None:
        for chunk in self.inner.poll():
            sent = self._sent.pop(chunk.request_id, self.clock.now())
            self._pending.append((sent + self.delay_s, chunk))

    def poll(self) -> list[Any]:
        self._drain()
        now = self.clock.now() + 1e-9
        ready = [c for t, c in self._pending if t <= now]
        self._pending = [(t, c) for t, c in self._pending if t > now]
        return ready

    def wait(self, timeout_s: float) -> bool:
        """Wait (wall time) for the real reply, so the simulation never runs ahead of the
        server; True only if a reply is already visible in simulated time."""
        if self.inner.wait(timeout_s):
            self._drain()
        now = self.clock.now() + 1e-9
        return any(t <= now for t, _ in self._pending)

    def take_failed(self) -> list[Any]:
        take = getattr(self.inner, "take_failed", None)
        return list(take()) if take is not None else []


class DonorAudio:
    """Replaces every audio block of a sensor packet with the next samples of a recorded
    episode's audio (looped if the rollout outlasts it), keeping the block's sample index and
    capture time."""

    def __init__(self, path: str | Path, channels: int, dtype: str) -> None:
        from ht_service.episodes import EpisodeReader

        with EpisodeReader(path) as r:
            audio = np.asarray(r.audio)
        if audio.ndim != 2 or audio.shape[0] == 0 or audio.shape[1] != channels:
            raise ValueError(
                f"donor {Path(path).name}: audio of shape {audio.shape}, need (n, {channels})"
            )
        if str(audio.dtype) != dtype:
            raise ValueError(f"donor {Path(path).name}: audio dtype {audio.dtype}, need {dtype}")
        self.path = Path(path)
        self.audio = audio
        self.pos = 0

    def __call__(self, packet: Any) -> Any:
        from client.interfaces import AudioBlock, SensorPacket

        blocks = []
        for b in packet.audio:
            n = len(b.samples)
            idx = (self.pos + np.arange(n)) % len(self.audio)
            self.pos += n
            blocks.append(AudioBlock(self.audio[idx], b.first_sample_index, b.capture_time_s,
                                     b.overflowed))  # fmt: skip
        return SensorPacket(audio=blocks, frames=packet.frames)


def rollout(
    task: Any,
    seed: int,
    setting: str,
    server: str,
    *,
    h: int = 2,
    added_latency_ms: float = 0.0,
    duration_s: float | None = None,
    record_path: str | Path | None = None,
    audio: str = "real",
    donors: list[Path] | None = None,
) -> dict[str, Any]:
    """One closed-loop rollout; returns `EpisodeResult.to_dict()` plus the wall time (and the
    donor episode of a "shuffled" rollout: `donors[seed % len(donors)]`)."""
    if audio not in AUDIO_CONDITIONS:
        raise ValueError(f"audio must be one of {AUDIO_CONDITIONS}, got {audio!r}")
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    t0 = time.monotonic()
    from client.sim.evaluate import run_policy_episode

    extra: dict[str, Any] = {}
    donor = None
    if audio == "shuffled":
        if not donors:
            raise ValueError("the shuffled-audio control needs donor episodes (none given)")
        donor = Path(donors[int(seed) % len(donors)])
        from client.sim.arm import SimSensors  # the simulator's capture format

        channels, dtype = int(task.audio_model.channels), SimSensors.audio_dtype
        extra["transform_packet"] = DonorAudio(donor, channels, dtype)
    base_model = task.audio_model
    if audio == "no_contact":
        task.audio_model = dataclasses.replace(base_model, contact_scale=0.0)
    try:
        out = _run(task, seed, setting, server, h, added_latency_ms, duration_s, record_path,
                   run_policy_episode, extra)  # fmt: skip
    finally:
        task.audio_model = base_model
    out["audio"] = audio
    out["audio_donor"] = None if donor is None else donor.name
    out["rollout_wall_s"] = round(time.monotonic() - t0, 3)
    return out


def _run(task, seed, setting, server, h, added_latency_ms, duration_s, record_path,
         run_policy_episode, extra) -> dict[str, Any]:  # fmt: skip
    if added_latency_ms and added_latency_ms > 0:
        delay_s = added_latency_ms / 1000.0
        # The simulator's episode with the client's replies delayed (no recording).
        r = run_policy_episode(
            task,
            seed,
            setting,
            server,
            h=h,
            duration_s=duration_s,
            robot_id=f"evidence-{task.name}-{setting}-{seed}-lat{delay_s}",
            wrap_source=lambda client: DelayedChunkSource(client, task.clock, delay_s),
            report_dropped_due=True,
            **extra,
        )
    else:
        r = run_policy_episode(
            task, seed, setting, server, h=h, duration_s=duration_s, out_path=record_path,
            **extra,
        )  # fmt: skip
    return r.to_dict()
