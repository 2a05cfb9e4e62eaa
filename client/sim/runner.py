"""Episode loops: the scripted expert through the safety layer (demonstrations), optionally
recorded to an episode file; shared bookkeeping for evaluation."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from client.runner import add_step, record_packet
from client.sim.tasks import Task


@dataclass
class EpisodeResult:
    task: str
    setting: str
    seed: int
    success: bool
    reward: float
    steps: int
    sim_time_s: float
    metrics: dict = field(default_factory=dict)
    path: str | None = None

    def to_dict(self) -> dict:
        return {
            "task": self.task,
            "setting": self.setting,
            "seed": self.seed,
            "success": bool(self.success),
            "reward": round(float(self.reward), 4),
            "steps": self.steps,
            "sim_time_s": round(self.sim_time_s, 3),
            "metrics": self.metrics,
            **({"path": self.path} if self.path else {}),
        }


def make_safety(task: Task, config=None):
    """The client's safety layer in front of the simulated arm (the same code a robot runs),
    with the task's contact limits unless `config` (a SafetyConfig) is given."""
    from client.safety import SafetyLayer

    cfg = task.safety_config() if config is None else config
    return SafetyLayer(task.arm, task.clock, cfg, tool=task.arm.tool)


def open_writer(path: Path, task: Task, metadata: dict | None = None):
    from ht_service.episodes import EpisodeWriter

    sens = task.sensors
    meta = {
        "source": "client.sim",
        "seed": task.seed,
        "hidden": task.hidden,
        "render_size": list(task.render_size) if task.render_size else None,
        "adc_bias": sens.adc_bias,
        "adc_scale": sens.adc_scale,
        **(metadata or {}),
    }
    return EpisodeWriter(
        path,
        task=task.name,
        setting=task.setting,
        audio_rate_hz=sens.audio_rate_hz,
        audio_channels=sens.audio_channels,
        audio_dtype=sens.audio_dtype,
        camera_rate_hz=sens.camera_rate_hz,
        control_rate_hz=task.arm.control_rate_hz,
        mic_latency_s=0.0,
        metadata=meta,
    )


def drain_sensors(task: Task, writer) -> None:
    """Take what the simulated sensors produced since the last poll; record it when writing."""
    packet = task.sensors.poll()
    if writer is not None:
        record_packet(writer, packet)


def run_expert_episode(
    task: Task,
    seed: int,
    setting: str = "train",
    *,
    out_path: str | Path | None = None,
    tail_s: float = 0.5,
    height_error_m: float = 0.0,
    safety_config=None,
) -> EpisodeResult:
    """One expert demonstration: reset, expert actions through the safety layer at the
    control rate until the expert is done (plus `tail_s` of holding), success and reward.
    With `out_path`, the episode is written with `ht_service.episodes.EpisodeWriter`;
    `safety_config` replaces the task's safety limits."""
    from client.sim.expert import make_expert

    task.reset(seed, setting)
    expert = make_expert(task, height_error_m)
    safety = make_safety(task, safety_config)
    dt = 1.0 / task.arm.control_rate_hz
    writer = open_writer(Path(out_path), task) if out_path is not None else None
    steps = 0
    tail = 0.0
    try:
        if writer is not None:
            writer.__enter__()
        drain_sensors(task, writer)
        while not task.done():
            t = steps * dt
            state = safety.read_state()
            action = expert.act()
            step = safety.step(action)
            if writer is not None:
                # the label is what the arm executed: the safety layer may have clamped the
                # expert's request (None when it refused the step), as client.runner.run_teleop
                executed = None if step.target is None else step.target.delta_ee
                add_step(writer, t, state, executed)
            steps += 1
            task.clock.sleep_until(steps * dt)
            drain_sensors(task, writer)
            if expert.finished:
                tail += dt
                if tail >= tail_s:
                    break
        success, reward = task.success(), task.reward()
        path = None
        if writer is not None:
            path = str(writer.finish(success=success, reward=reward))
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        safety.stop("episode end")
    return EpisodeResult(
        task.name, setting, int(seed), success, reward, steps, task.sim.time, task.metrics(), path
    )


def summarize(results: list[EpisodeResult]) -> dict:
    """Success rate and mean reward per setting, with a 95 % Wilson interval on success."""
    out: dict = {}
    for setting in sorted({r.setting for r in results}):
        rs = [r for r in results if r.setting == setting]
        n = len(rs)
        k = sum(r.success for r in rs)
        p = k / n
        z = 1.96
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        out[setting] = {
            "episodes": n,
            "success_rate": round(p, 4),
            "success_ci95": [
                round(float(max(0.0, centre - half)), 4),
                round(float(min(1.0, centre + half)), 4),
            ],
            "mean_reward": round(float(np.mean([r.reward for r in rs])), 4),
        }
    return out
