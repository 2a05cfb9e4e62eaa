"""`SimArm`, `SimSensors` and `SimClock`: the simulator behind the client's interfaces, so the
executor, safety layer and streaming client drive it exactly as they drive a real robot."""

from __future__ import annotations

import time

import numpy as np

from client.interfaces import Arm, ArmState, ArmTarget, Clock, SensorPacket, SensorSource
from client.kinematics import FR3
from client.sim.sim import Simulation


class SimArm(Arm):
    """The simulated Franka Research 3 (client.sim.mjcf): executes `ArmTarget.q` (joint targets)
    reached over the target's duration by the joint servo. `tool` is the flange -> tool-point
    transform the reported `ee_pose` includes (pass it to
    `client.kinematics.ik(..., tool=arm.tool)`); `robot` is the FR3's joint limits, which IK and
    the safety layer read."""

    robot = FR3

    def __init__(self, sim: Simulation, control_rate_hz: float = 30.0) -> None:
        if control_rate_hz <= 0:
            raise ValueError(f"control_rate_hz must be positive, got {control_rate_hz}")
        self.sim = sim
        self.control_rate_hz = float(control_rate_hz)
        self.tool = sim.tool_tcp.copy()
        self.stopped = False
        self.command_times: list[float] = []  # simulated times of commands and holds (tests,
        self.hold_times: list[float] = []  # status lines)

    def state(self) -> ArmState:
        t = self.sim.time
        return ArmState(
            time_s=t,
            q=self.sim.q,
            dq=self.sim.dq,
            ee_pose=self.sim.tcp_pose(),
            wrench=self.sim.external_wrench,
            wrench_time_s=t,
        )

    def command(self, target: ArmTarget) -> None:
        if self.stopped:
            raise RuntimeError("SimArm was stopped; further commands are refused")
        q = np.asarray(target.q, dtype=np.float64)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"target.q must be 7 finite joint positions, got {q!r}")
        duration = float(target.duration_s)
        if not np.isfinite(duration) or duration <= 0:
            raise ValueError(f"target.duration_s must be positive, got {target.duration_s}")
        self.sim.command_q(q, duration)
        self.command_times.append(self.sim.time)

    def hold(self) -> None:
        self.sim.hold()
        self.hold_times.append(self.sim.time)

    def stop(self) -> None:
        self.sim.hold()
        self.stopped = True


class SimClock(Clock):
    """Simulated time. `sleep_until(t)` advances the simulation to t. With `realtime=True` the
    clock also follows the wall clock (sleeping as needed and stepping the physics to catch up),
    so network latency to a policy server costs simulated time as it would on a robot."""

    def __init__(self, sim: Simulation, realtime: bool = False) -> None:
        self.sim = sim
        self.realtime = bool(realtime)
        self._wall0 = time.monotonic() - sim.time

    def now(self) -> float:
        if self.realtime:
            return time.monotonic() - self._wall0
        return self.sim.time

    def sleep_until(self, t_s: float) -> None:
        if self.realtime:
            delay = t_s - self.now()
            if delay > 0:
                time.sleep(delay)
        self.sim.advance_to(t_s)

    def catch_up(self) -> None:
        """Realtime mode: step the physics to the wall clock's now (no-op otherwise)."""
        if self.realtime:
            self.sim.advance_to(self.now())


class SimSensors(SensorSource):
    """Synthesised contact audio (4 channels, 32 kHz, uint16 from a biased ADC) and rendered
    camera frames (JPEG, 30 Hz) for everything simulated since the last poll."""

    audio_dtype = "uint16"

    def __init__(self, sim: Simulation, clock: SimClock | None = None) -> None:
        self.sim = sim
        self.clock = clock
        self.audio_rate_hz = int(sim.audio_model.rate_hz)
        self.audio_channels = int(sim.audio_model.channels)
        self.camera_rate_hz = float(sim.camera_rate_hz)
        self.adc_bias = float(sim.audio_model.adc_bias)
        self.adc_scale = float(sim.audio_model.adc_scale)

    def poll(self) -> SensorPacket:
        if self.clock is not None:
            self.clock.catch_up()
        return SensorPacket(audio=self.sim.take_audio(), frames=self.sim.take_frames())

    def close(self) -> None:
        self.sim.close()
