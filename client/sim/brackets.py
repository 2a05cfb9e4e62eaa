"""Brackets for the learned policies: an audio-only scripted oracle and a blind scripted policy.

* `AudioOracle` knows everything the camera shows (where the pancake / bowl / slider is) but not the
  hidden height. It descends at the expert's slow approach speed and decides that it has touched
  only from the decoded microphone samples (`ContactDetector`: an onset in the 1-8 kHz band that
  stays loud for `sustain_frames` 10 ms frames; a knock, however loud, rings out in one or two
  frames). The height it then believes is its own commanded height at the onset's sample time;
  it finishes with the expert's motion for that belief. What a policy that listens can reach.
* `BlindPolicy` is the same expert with a fixed guess of the hidden height (the middle of its
  range): what a policy that cannot sense contact can reach.

`run_bracket_episode(task, seed, setting, "oracle" | "blind")` runs one episode through the
client's safety layer, like the expert's demonstrations (`client.sim.runner`).
"""

from __future__ import annotations

import copy

import numpy as np
from scipy import signal

from client.sim.expert import (
    SLOW_MPS,
    SLOW_ZONE_M,
    Style,
    WaypointExpert,
    spatula_waypoints,
    spoon_waypoints,
    zipper_waypoints,
)
from client.sim.runner import EpisodeResult, make_safety
from client.sim.tasks import SpatulaTask, SpoonTask, Task, ZipperTask

BRACKETS = ("oracle", "blind")


def _height_key(task: Task) -> str:
    if isinstance(task, SpatulaTask):
        return "floor_z"
    if isinstance(task, SpoonTask):
        return "bottom_z"
    if isinstance(task, ZipperTask):
        return "rail_z"
    raise TypeError(f"no bracket for task {type(task).__name__}")


def height_range(task: Task) -> tuple[float, float]:
    """(lowest, highest) possible hidden surface height of the task, m."""
    if isinstance(task, SpatulaTask):
        return task.floor_range
    if isinstance(task, ZipperTask):
        return task.rail_range
    lo, hi = task.depth_range
    return (task.rim_z - hi, task.rim_z - lo)


def _waypoints(task: Task, start: np.ndarray, surface_z: float) -> list:
    """The expert's waypoints for a believed surface height (nothing else changes)."""
    believed = copy.copy(task)
    believed.hidden = {**task.hidden, _height_key(task): float(surface_z)}
    if isinstance(task, SpatulaTask):
        return spatula_waypoints(believed, start, 0.0, Style())
    if isinstance(task, ZipperTask):
        return zipper_waypoints(believed, start, 0.0, Style())
    return spoon_waypoints(believed, start, 0.0, Style())


class ContactDetector:
    """Contact onset from decoded audio only (volts, any number of channels).

    Frames of `frame_s` of the channel mean, in each of `bands` ((low Hz, high Hz), ratio):
    the piezo's strain band (a pressing contact) and the friction/impact band. The noise floor
    of a band is its median frame energy since `start_floor()`; a frame is loud when any band
    exceeds its ratio x its floor. Contact = `sustain_frames` consecutive loud frames; the onset
    is the first of them. A per-frame threshold alone (`sustain_frames=1`) fires on knocks."""

    BANDS = (((20.0, 300.0), 8.0), ((1000.0, 8000.0), 4.0))

    def __init__(
        self,
        rate_hz: int,
        *,
        bands=BANDS,
        frame_s: float = 0.01,
        sustain_frames: int = 5,
        min_floor_frames: int = 8,
    ) -> None:
        self.rate_hz = int(rate_hz)
        self.frame = round(frame_s * rate_hz)
        self.bands = tuple((tuple(b), float(r)) for b, r in bands)
        self.sustain = int(sustain_frames)
        self.min_floor = int(min_floor_frames)
        self._sos = [
            signal.butter(4, b, btype="band", fs=rate_hz, output="sos") for b, _ in self.bands
        ]
        self._zi = [np.zeros((sos.shape[0], 2)) for sos in self._sos]
        self._buf = np.zeros((0, len(self.bands)))
        self.energies: list[np.ndarray] = []  # per frame (one value per band), from sample 0
        self._floor_from: int | None = None
        self._run = 0
        self.onset_sample: int | None = None

    def start_floor(self) -> None:
        """Frames from now on count towards the noise floor (call once motion is steady)."""
        if self._floor_from is None:
            self._floor_from = len(self.energies)

    def push(self, volts: np.ndarray) -> bool:
        """Add decoded samples (n,) or (n, channels); True once contact was detected."""
        x = np.asarray(volts, dtype=np.float64)
        if x.ndim == 2:
            x = x.mean(axis=1)
        ys = []
        for i, sos in enumerate(self._sos):
            y, self._zi[i] = signal.sosfilt(sos, x, zi=self._zi[i])
            ys.append(y)
        self._buf = np.concatenate([self._buf, np.stack(ys, axis=1)])
        while self._buf.shape[0] >= self.frame:
            e = np.mean(self._buf[: self.frame] ** 2, axis=0)
            self._buf = self._buf[self.frame :]
            self._frame(e)
        return self.onset_sample is not None

    def _frame(self, e: np.ndarray) -> None:
        self.energies.append(e)
        if self.onset_sample is not None or self._floor_from is None:
            return
        floor_frames = self.energies[self._floor_from : len(self.energies) - 1 - self._run]
        if len(floor_frames) < self.min_floor:
            return
        floor = np.median(np.asarray(floor_frames), axis=0)
        ratios = np.array([r for _, r in self.bands])
        if np.any(e > ratios * floor):
            self._run += 1
            if self._run >= self.sustain:
                self.onset_sample = (len(self.energies) - self._run) * self.frame
        else:
            self._run = 0


class AudioOracle:
    """Probe down slowly, stop on the sound of contact, finish with the expert's motion for
    the height heard. Call `act(volts)` once per control step with the decoded audio that
    arrived since the last step; it returns the 6-D action."""

    def __init__(self, task: Task, detector: ContactDetector | None = None) -> None:
        self.task = task
        self.dt = 1.0 / task.arm.control_rate_hz
        self.start = task.arm.state().ee_pose.copy()
        lo, hi = height_range(task)
        x0, y0, _ = self.start[:3, 3]
        from client.sim.expert import Waypoint

        self._probe = WaypointExpert(
            [
                Waypoint((x0, y0, hi + SLOW_ZONE_M), speed_mps=0.08),
                Waypoint((x0, y0, lo - 0.01), speed_mps=SLOW_MPS),
            ],
            self.start,
            self.dt,
        )
        self.detector = detector or ContactDetector(task.sensors.audio_rate_hz)
        self._cmd: list[tuple[float, float]] = []  # (time, commanded tool z) per step
        self._t = 0.0
        self._slow_since: float | None = None
        self.belief_z: float | None = None
        self._finish: WaypointExpert | None = None

    @property
    def finished(self) -> bool:
        return self._finish is not None and self._finish.finished

    def act(self, volts: np.ndarray | None) -> np.ndarray:
        if volts is not None and len(volts) and self._finish is None:
            heard = self.detector.push(volts)
            if heard:
                t_on = self.detector.onset_sample / self.detector.rate_hz
                ts, zs = zip(*self._cmd, strict=True)
                self.belief_z = float(np.interp(t_on, ts, zs))
                pose = self._probe.pose()
                self._finish = WaypointExpert(
                    _waypoints(self.task, self.start, self.belief_z)[1:], pose, self.dt
                )
        if self._finish is not None:
            action = self._finish.act()
        else:
            if self._probe.index >= 1 and self._slow_since is None:
                self._slow_since = self._t
            if self._slow_since is not None and self._t >= self._slow_since + 0.15:
                self.detector.start_floor()
            self._cmd.append((self._t, float(self._probe.pos[2])))
            action = self._probe.act()
        self._t += self.dt
        self._cmd.append((self._t, float(self._probe.pos[2])))
        return action


class BlindPolicy:
    """The expert's motion for a fixed guess of the hidden height (default: mid-range)."""

    def __init__(self, task: Task, guess_z: float | None = None) -> None:
        lo, hi = height_range(task)
        self.guess_z = float((lo + hi) / 2 if guess_z is None else guess_z)
        start = task.arm.state().ee_pose.copy()
        dt = 1.0 / task.arm.control_rate_hz
        self._expert = WaypointExpert(_waypoints(task, start, self.guess_z), start, dt)

    @property
    def finished(self) -> bool:
        return self._expert.finished

    def act(self, volts: np.ndarray | None) -> np.ndarray:
        return self._expert.act()


def run_bracket_episode(
    task: Task,
    seed: int,
    setting: str = "train",
    bracket: str = "oracle",
    *,
    tail_s: float = 0.5,
    safety_config=None,
    on_start=None,
    duration_s: float | None = None,
    blind_guess_z: float | None = None,
) -> EpisodeResult:
    """One episode of a bracket policy through the safety layer (the task's limits, or
    `safety_config`); metrics add `belief_z` (None: the oracle heard nothing) and the true
    height (for analysis). The task's contact limits sit above its failure force (a backstop,
    `Task.safety_config`), so the layer cannot rescue a too-deep blind guess. `on_start(task,
    policy)` is called after the reset (tests attach step hooks there). `duration_s` caps the
    episode (as `ht sim eval --duration`); `blind_guess_z` replaces the blind policy's
    mid-range guess of the surface height."""
    if bracket not in BRACKETS:
        raise ValueError(f"bracket must be one of {BRACKETS}, got {bracket!r}")
    task.reset(seed, setting)
    policy = AudioOracle(task) if bracket == "oracle" else BlindPolicy(task, blind_guess_z)
    safety = make_safety(task, safety_config)
    if on_start is not None:
        on_start(task, policy)
    sens = task.sensors
    dt = 1.0 / task.arm.control_rate_hz
    steps, tail = 0, 0.0
    sens.poll()
    volts = None
    try:
        while not task.done() and (duration_s is None or task.sim.time < duration_s - 1e-9):
            safety.read_state()
            safety.step(policy.act(volts))
            steps += 1
            task.clock.sleep_until(steps * dt)
            blocks = sens.poll().audio
            volts = (
                (np.concatenate([b.samples for b in blocks]).astype(np.float64) - sens.adc_bias)
                / sens.adc_scale
                if blocks
                else None
            )
            if policy.finished:
                tail += dt
                if tail >= tail_s:
                    break
        success, reward = task.success(), task.reward()
    finally:
        safety.stop("episode end")
    key = _height_key(task)
    belief = policy.belief_z if bracket == "oracle" else policy.guess_z
    metrics = {
        **task.metrics(),
        "bracket": bracket,
        "belief_z": None if belief is None else round(belief, 5),
        "true_z": round(task.hidden[key], 5),
    }
    return EpisodeResult(
        task.name, setting, int(seed), success, reward, steps, task.sim.time, metrics
    )
