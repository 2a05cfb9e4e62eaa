"""Unlabelled play data: exploratory, contact-making motions recorded as ordinary episode files.

`ht sim play --task T -n N --out DIR` records episodes for audio-visual pre-training
(`ht pretrain avid`), which needs clips where sound and sight vary together, not successful
demonstrations. Each episode is a chain of random strokes from the task's start pose:

1. move (at a random speed) to a random point above a box around the start position (the
   region the task's tools work in: the experts move along +x from there);
2. descend at a random slow speed until the measured contact force passes a random threshold
   (a guarded move: the controller senses the surface, it is never told where it is) or a
   lowest height is reached;
3. on contact: press a random extra depth, dwell, then maybe slide a random distance along the
   surface with a random tilt (scraping, scooping);
4. lift a random height, and start the next stroke; a share of strokes stay in the air.

Only the public Task interface is used (`reset`, `start_pose` through the arm's reported pose,
`arm`, `clock`, `sensors`, `done`), with the same safety layer and episode writer as the expert
demonstrations, so the controller works with any task and arm the simulator provides. Actions
are the deltas the arm executed (as in demonstrations); the episode's `success` is recorded as
unknown and its metadata says `"play": true`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["PlayConfig", "PlayController", "run_play_episode"]


@dataclass(frozen=True)
class PlayConfig:
    """Ranges the random strokes are drawn from (metres, seconds, newtons, radians)."""

    x_box_m: tuple[float, float] = (-0.02, 0.08)  # stroke start, relative to the start pose
    y_box_m: tuple[float, float] = (-0.03, 0.03)
    move_speed_mps: tuple[float, float] = (0.03, 0.08)
    descend_speed_mps: tuple[float, float] = (0.015, 0.05)
    max_descent_m: float = 0.16  # below the start height, when nothing is touched
    min_height_m: float = 0.025  # never aim below this (base frame)
    contact_force_n: tuple[float, float] = (2.0, 12.0)  # guarded-move threshold
    press_m: tuple[float, float] = (0.0, 0.0015)  # extra depth after contact
    dwell_s: tuple[float, float] = (0.0, 0.4)
    slide_p: float = 0.6  # share of contacts followed by a slide
    slide_m: tuple[float, float] = (0.005, 0.04)
    slide_speed_mps: tuple[float, float] = (0.01, 0.04)
    tilt_rad: tuple[float, float] = (-0.45, 0.1)  # pitch during a slide
    lift_m: tuple[float, float] = (0.01, 0.06)
    air_p: float = 0.15  # share of strokes that stop in the air at a random height
    duration_frac: tuple[float, float] = (0.7, 1.0)  # of the task's max_duration_s

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if isinstance(v, tuple) and not v[0] <= v[1]:
                raise ValueError(f"PlayConfig.{name} must be (low, high) with low <= high, got {v}")
        for name in ("slide_p", "air_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PlayConfig.{name} must be in [0, 1]")


def _ry(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class PlayController:
    """Random strokes as a per-step action stream: `act(force_n)` -> (6,) delta.

    Like the scripted experts it integrates its own commanded pose, so its actions are the
    motion it means; `force_n` is the measured contact force before the step (the guard)."""

    def __init__(self, start_pose: np.ndarray, dt: float, rng: np.random.Generator,
                 cfg: PlayConfig | None = None) -> None:  # fmt: skip
        self.cfg = cfg or PlayConfig()
        self.dt = float(dt)
        self.rng = rng
        start = np.asarray(start_pose, dtype=float)
        self.start = start[:3, 3].copy()
        self._R0 = start[:3, :3].copy()
        self.pos = self.start.copy()
        self.pitch = 0.0
        self.floor_z = max(self.cfg.min_height_m, self.start[2] - self.cfg.max_descent_m)
        self.contacts = 0  # strokes that ended on a sensed contact
        self.strokes = 0
        self._plan: list[dict] = []
        self._new_stroke()

    def _u(self, lo_hi: tuple[float, float]) -> float:
        return float(self.rng.uniform(*lo_hi))

    def pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = _ry(self.pitch) @ self._R0
        T[:3, 3] = self.pos
        return T

    def _new_stroke(self) -> None:
        c = self.cfg
        self.strokes += 1
        x = self.start[0] + self._u(c.x_box_m)
        y = self.start[1] + self._u(c.y_box_m)
        # travel at a random height above the current one (never above the start height)
        above = float(np.clip(self.pos[2] + self._u(c.lift_m), self.floor_z + 0.02, self.start[2]))
        if self.rng.uniform() < 0.5:  # half the strokes travel lower, to reach the surface sooner
            above = float(self.rng.uniform(self.floor_z + 0.02, above))
        self._plan = [
            {"kind": "move", "goal": np.array([x, y, above]), "pitch": 0.0,
             "speed": self._u(c.move_speed_mps)},
        ]  # fmt: skip
        if self.rng.uniform() < c.air_p:
            z = self.rng.uniform(self.floor_z + 0.01, above)
            self._plan.append({"kind": "move", "goal": np.array([x, y, z]), "pitch": 0.0,
                               "speed": self._u(c.descend_speed_mps)})  # fmt: skip
            self._plan.append({"kind": "dwell", "t": self._u(c.dwell_s)})
        else:
            self._plan.append({"kind": "descend", "speed": self._u(c.descend_speed_mps),
                               "force": self._u(c.contact_force_n)})  # fmt: skip

    def _after_contact(self) -> None:
        c = self.cfg
        self.contacts += 1
        z = self.pos[2] - self._u(c.press_m)
        plan = [{"kind": "move", "goal": np.array([*self.pos[:2], z]), "pitch": self.pitch,
                 "speed": 0.01}, {"kind": "dwell", "t": self._u(c.dwell_s)}]  # fmt: skip
        top = z + self._u(c.lift_m)
        if self.rng.uniform() < c.slide_p:
            ang = self.rng.uniform(0, 2 * np.pi)
            d = self._u(c.slide_m)
            goal = np.array([self.pos[0] + d * np.cos(ang), self.pos[1] + d * np.sin(ang), z])
            lo = self.start[:2] + np.array([c.x_box_m[0], c.y_box_m[0]]) - 0.02
            hi = self.start[:2] + np.array([c.x_box_m[1], c.y_box_m[1]]) + 0.02
            goal[:2] = np.clip(goal[:2], lo, hi)
            plan.append({"kind": "move", "goal": goal, "pitch": self._u(c.tilt_rad),
                         "speed": self._u(c.slide_speed_mps)})  # fmt: skip
        plan.append({"kind": "move", "goal": None, "lift_to": top, "pitch": 0.0,
                     "speed": self._u(c.move_speed_mps)})  # fmt: skip
        self._plan = plan

    def _move_towards(self, goal: np.ndarray, pitch: float, speed: float) -> bool:
        err = goal - self.pos
        dist = float(np.linalg.norm(err))
        step = speed * self.dt
        self.pos = goal.copy() if dist <= step else self.pos + err * (step / dist)
        dp = pitch - self.pitch
        pstep = 0.4 * self.dt
        self.pitch = pitch if abs(dp) <= pstep else self.pitch + np.sign(dp) * pstep
        return dist <= step and abs(dp) <= pstep

    def act(self, force_n: float) -> np.ndarray:
        from ht_service.geometry import pose_delta

        before = self.pose()
        if not self._plan:
            self._new_stroke()
        seg = self._plan[0]
        done = False
        if seg["kind"] == "dwell":
            seg["t"] -= self.dt
            done = seg["t"] <= 0
        elif seg["kind"] == "descend":
            if force_n >= seg["force"]:
                self._after_contact()
                return pose_delta(before, self.pose())
            goal = np.array([*self.pos[:2], self.floor_z])
            done = self._move_towards(goal, self.pitch, seg["speed"])
        else:
            if seg["goal"] is None:  # a lift: straight up from wherever the slide ended
                seg["goal"] = np.array([*self.pos[:2], seg.pop("lift_to")])
            done = self._move_towards(seg["goal"], seg["pitch"], seg["speed"])
        if done:
            self._plan.pop(0)
        return pose_delta(before, self.pose())


def run_play_episode(task, seed: int, setting: str = "train", *, out_path=None,
                     cfg: PlayConfig | None = None) -> dict:  # fmt: skip
    """One play episode of `task` (reset with `seed`), optionally written to `out_path`;
    returns a summary (steps, strokes, sensed contacts, peak force, path)."""
    from client.runner import add_step
    from client.sim.runner import drain_sensors, make_safety, open_writer

    cfg = cfg or PlayConfig()
    task.reset(seed, setting)
    rng = np.random.default_rng([int(seed), 77])
    dt = 1.0 / task.arm.control_rate_hz
    ctl = PlayController(task.arm.state().ee_pose, dt, rng, cfg)
    duration = float(task.max_duration_s) * float(rng.uniform(*cfg.duration_frac))
    safety = make_safety(task)
    meta = {"play": True, "controller": "client.sim.play", "play_config": asdict(cfg)}
    writer = open_writer(Path(out_path), task, meta) if out_path is not None else None
    steps = 0
    peak = 0.0
    path = None
    try:
        if writer is not None:
            writer.__enter__()
        drain_sensors(task, writer)
        while steps * dt < duration and not task.done():
            state = safety.read_state()
            force = state.force_n
            peak = max(peak, force)
            step = safety.step(ctl.act(force))
            if writer is not None:
                executed = None if step.target is None else step.target.delta_ee
                add_step(writer, steps * dt, state, executed)
            steps += 1
            task.clock.sleep_until(steps * dt)
            drain_sensors(task, writer)
        if writer is not None:
            path = str(writer.finish(success=None, reward=None))
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        safety.stop("episode end")
    return {
        "task": task.name,
        "setting": setting,
        "seed": int(seed),
        "steps": steps,
        "strokes": ctl.strokes,
        "contacts": ctl.contacts,
        "peak_force_n": round(peak, 2),
        **({"path": path} if path else {}),
    }
