"""Closed-loop rollouts for the evidence run, through the real service.

Every rollout is `ht sim eval`'s episode (`client.sim.evaluate.run_policy_episode`: streaming
client -> executor with `sync=True` -> safety layer -> simulated arm). With an added serving
latency L, the same loop runs with the streaming client wrapped (its `wrap_source` seam) in
`DelayedChunkSource`: every reply becomes visible to the executor L
seconds of *simulated* time after its request, as a slower server would make it on a robot.
The simulation still waits for the real reply (so results do not depend on this machine's
speed); the executor then drops the actions whose time has passed, which is what latency costs.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

__all__ = ["DelayedChunkSource", "rollout"]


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
) -> dict[str, Any]:
    """One closed-loop rollout; returns `EpisodeResult.to_dict()` plus the wall time."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    t0 = time.monotonic()
    from client.sim.evaluate import run_policy_episode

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
        )
    else:
        r = run_policy_episode(
            task, seed, setting, server, h=h, duration_s=duration_s, out_path=record_path
        )
    out = r.to_dict()
    out["rollout_wall_s"] = round(time.monotonic() - t0, 3)
    return out
