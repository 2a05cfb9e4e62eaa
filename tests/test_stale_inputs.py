"""Faults driven through the real parts, timed on the wall clock: a frozen camera, silent
microphones, a server stopped for 2 s (SIGSTOP on the real uvicorn process), a killed server and
an arm whose state read fails. For each, the arm holds within one control period of the input
going stale, and the run resumes or ends cleanly. The server is `uvicorn ht_service:app` in its
own process on 127.0.0.1 (its default bundle); the sensors are an episode file replayed live."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import pytest
from live_service import free_port
from test_client_service import _LoggingArm as LoggingArm

from client.clocks import WallClock
from client.executor import Executor
from client.interfaces import SensorPacket, SensorSource
from client.safety import SafetyConfig, SafetyLayer, SafetyStopError
from client.sources.replay import EpisodeReplay
from client.stream import StreamClient

DT = 1 / 30
JITTER_S = 0.03  # wake-up jitter of a loaded 2-core host, on top of the one-period bound


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    from ht_service.synthetic import write_synthetic_dataset

    # 10 s of recorded sensors: longer than every run below
    return write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 1, seed=7, n_steps=300)[0]


class _Server:
    """`uvicorn ht_service:app` as a child process (so it can be paused and killed)."""

    def __init__(self) -> None:
        self.port = free_port()
        env = {**os.environ, "HT_PORT": str(self.port)}
        env.pop("HT_BUNDLE", None)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "ht_service:app", "--host", "127.0.0.1",
             "--port", str(self.port), "--log-level", "warning"],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        from server_helpers import wait_ready

        wait_ready(f"http://127.0.0.1:{self.port}", timeout_s=90)

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
        self.proc.wait(10)


@pytest.fixture
def server():
    srv = _Server()
    yield srv
    srv.close()


class _Faulty(SensorSource):
    """The replayed episode, with its camera or its microphones silenced between two times."""

    def __init__(self, inner: EpisodeReplay) -> None:
        self.inner = inner
        self.audio_rate_hz = inner.audio_rate_hz
        self.audio_channels = inner.audio_channels
        self.audio_dtype = inner.audio_dtype
        self.camera_rate_hz = inner.camera_rate_hz
        self.mute: tuple[str, float, float] | None = None  # (kind, from, to) on the clock
        self.delivered = {"camera": [], "audio": []}  # capture time of each frame / block end

    def poll(self) -> SensorPacket:
        packet = self.inner.poll()
        if self.mute is not None:
            kind, t0, t1 = self.mute
            if kind == "camera":
                packet.frames = [f for f in packet.frames if not t0 <= f.capture_time_s < t1]
            else:
                packet.audio = [b for b in packet.audio if not t0 <= b.capture_time_s < t1]
        self.delivered["camera"] += [f.capture_time_s for f in packet.frames]
        self.delivered["audio"] += [
            b.capture_time_s + len(b.samples) / self.audio_rate_hz for b in packet.audio
        ]
        return packet


class _LoggingArm(LoggingArm):
    """The logging ideal arm, whose state reads can be made to fail, and which logs its stop."""

    def __init__(self, clock) -> None:
        super().__init__(clock)
        self.fail_reads_after: float | None = None
        self.first_failed_read: float | None = None

    def state(self):
        now = self.clock.now()
        if self.fail_reads_after is not None and now >= self.fail_reads_after:
            if self.first_failed_read is None:
                self.first_failed_read = now
            raise OSError("arm state read failed (injected)")
        return super().state()

    def stop(self) -> None:
        super().stop()
        self.stop_time = self.clock.now()


class _Rig(NamedTuple):
    clock: WallClock
    arm: _LoggingArm
    safety: SafetyLayer
    sensors: _Faulty
    client: StreamClient
    ex: Executor
    before_tick: Any


def _rig(server: _Server, episode: Path) -> _Rig:
    clock = WallClock()
    arm = _LoggingArm(clock)
    safety = SafetyLayer(arm, clock, SafetyConfig())
    replay = EpisodeReplay(episode, clock, start_s=clock.now() - 2.0)
    sensors = _Faulty(replay)
    client = StreamClient(
        server.ws_url, audio_rate_hz=sensors.audio_rate_hz,
        audio_channels=sensors.audio_channels, audio_dtype=sensors.audio_dtype,
        camera_rate_hz=sensors.camera_rate_hz, backoff_initial_s=0.05, backoff_max_s=0.2,
    ).start()  # fmt: skip
    assert client.wait_connected(20), client.fatal_error
    ex = Executor(safety, client, clock, h=2, request_timeout_s=0.5)

    def before_tick(_t: float) -> None:
        packet = sensors.poll()
        client.send_packet(packet)
        ex.note_inputs(packet, sensors.audio_rate_hz)

    return _Rig(clock, arm, safety, sensors, client, ex, before_tick)


@pytest.fixture
def rig(server, episode):
    """The rig of `_rig`, taken down after the test whatever happened."""
    parts = _rig(server, episode)
    yield parts
    parts.ex.stop()
    parts.client.close()
    parts.sensors.inner.close()


def _run(ex: Executor, before_tick, duration_s: float) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def run() -> None:
        try:
            ex.run(duration_s=duration_s, before_tick=before_tick)
        except BaseException as exc:
            out["error"] = exc

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    return worker, out


def _first_after(times: list[float], t: float) -> float:
    return min(x for x in times if x >= t)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["camera", "audio"])
def test_a_frozen_source_holds_the_arm_and_it_resumes(rig, kind) -> None:
    clock, arm, safety, sensors, ex, before_tick = (
        rig.clock,
        rig.arm,
        rig.safety,
        rig.sensors,
        rig.ex,
        rig.before_tick,
    )
    worker, out = _run(ex, before_tick, 5.0)
    time.sleep(1.5)
    assert ex.stats.executed >= 10
    t_freeze = clock.now()
    sensors.mute = (kind, t_freeze, t_freeze + 1.5)
    worker.join(10)
    assert "error" not in out, out
    limit = safety.config.max_frame_age_s if kind == "camera" else safety.config.max_audio_age_s
    # Stale from when the newest input delivered before the freeze is older than the limit.
    newest = max(t for t in sensors.delivered[kind] if t < t_freeze + 1.0)
    stale_at = newest + limit
    held_at = _first_after(arm.hold_times, stale_at - DT)
    print(f"\n{kind} frozen: held {1e3 * (held_at - stale_at):.1f} ms after stale")
    assert held_at - stale_at <= DT + JITTER_S, (held_at - stale_at, arm.hold_times)
    reason = f"{kind}_stale"
    assert ex.stats.stale_ticks[reason] > 0 and safety.interventions[reason] >= 1
    # Nothing was commanded while stale, and the run resumed once inputs were fresh again.
    assert not [t for t in arm.command_times if stale_at + DT < t < t_freeze + 1.5]
    assert [t for t in arm.command_times if t > t_freeze + 1.6]


def _hold_after_last_action(arm: _LoggingArm, safety: SafetyLayer, after: float) -> float:
    """Seconds from the end of the last action's control period (the arm needed a fresh one
    then) to the hold that followed."""
    last = max(t for t in arm.command_times if t <= _first_after(arm.hold_times, after))
    held = _first_after(arm.hold_times, last)
    return held - (last + safety.period_s)


@pytest.mark.slow
def test_server_paused_for_2_s_holds_and_resumes(rig, server) -> None:
    clock, arm, safety, ex, before_tick = rig.clock, rig.arm, rig.safety, rig.ex, rig.before_tick
    worker, out = _run(ex, before_tick, 6.0)
    time.sleep(1.5)
    executed = ex.stats.executed
    assert executed >= 10
    t_pause = clock.now()
    server.proc.send_signal(signal.SIGSTOP)
    time.sleep(2.0)
    server.proc.send_signal(signal.SIGCONT)
    worker.join(15)
    assert "error" not in out, out
    late = _hold_after_last_action(arm, safety, t_pause)
    print(f"\nserver paused: held {1e3 * late:.1f} ms after the last action's period")
    assert late <= DT + JITTER_S, late
    assert [t for t in arm.command_times if t > t_pause + 2.2], "no actions after the pause"
    assert ex.stats.executed > executed


@pytest.mark.slow
def test_server_killed_holds_and_the_run_ends_cleanly(rig, server) -> None:
    clock, arm, safety, ex, before_tick = rig.clock, rig.arm, rig.safety, rig.ex, rig.before_tick
    worker, out = _run(ex, before_tick, 3.5)
    time.sleep(1.5)
    t_kill = clock.now()
    server.proc.kill()
    worker.join(10)
    assert not worker.is_alive() and "error" not in out, out
    late = _hold_after_last_action(arm, safety, t_kill)
    print(f"\nserver killed: held {1e3 * late:.1f} ms after the last action's period")
    assert late <= DT + JITTER_S, late
    assert not [t for t in arm.command_times if t > t_kill + 0.5]
    assert not safety.stopped and safety.held  # ended by the run, holding, not by a fault


@pytest.mark.slow
def test_arm_state_read_error_stops_cleanly_in_the_same_tick(rig) -> None:
    clock, arm, safety, ex, before_tick = rig.clock, rig.arm, rig.safety, rig.ex, rig.before_tick
    worker, out = _run(ex, before_tick, 5.0)
    time.sleep(1.5)
    t_fail = clock.now() + 0.2
    arm.fail_reads_after = t_fail
    worker.join(10)
    assert isinstance(out.get("error"), SafetyStopError), out
    assert safety.stopped and "reading the arm state" in safety.stop_reason
    assert arm.stopped  # the arm was stopped by the guard, not left running
    failed = arm.first_failed_read
    assert failed is not None and failed >= t_fail
    assert not [t for t in arm.command_times if t >= failed]  # nothing after a bad read
    stop_after = arm.stop_time - failed
    print(f"\narm read error: stopped {1e3 * stop_after:.1f} ms after the first failing read")
    assert stop_after <= DT + JITTER_S
