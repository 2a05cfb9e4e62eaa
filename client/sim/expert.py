"""Scripted experts that know the hidden geometry (floor height, bowl depth).

Each expert follows a list of tool-point waypoints at set speeds and emits one 6-D delta
end-effector action per control step (convention in `ht_service.geometry`: base-frame
translation, extrinsic XYZ rotation delta left-multiplied). It integrates its own commanded
pose, as the safety layer chains targets, so its actions are exactly the motion it means; a
clamp or contact does not make it drift. The slow final approach and the 2 mm press below
the (known) surface is the behaviour a policy has to learn to do from sound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from client.sim.tasks import SpatulaTask, SpoonTask, Task, ZipperTask


def _geometry():
    from ht_service import geometry

    return geometry


def _ry(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class Waypoint:
    """Tool point position (m), pitch about the base y axis from straight down (rad), speed."""

    pos: tuple[float, float, float]
    pitch: float = 0.0
    speed_mps: float = 0.05
    pitch_speed_rps: float = 0.4
    dwell_s: float = 0.0


class WaypointExpert:
    """Follows waypoints with a commanded pose; `act()` returns the next (6,) action."""

    def __init__(self, waypoints: list[Waypoint], start_pose: np.ndarray, dt: float) -> None:
        if not waypoints:
            raise ValueError("waypoints must not be empty")
        self.waypoints = waypoints
        self.dt = float(dt)
        self.pos = np.asarray(start_pose, float)[:3, 3].copy()
        # Pitch is counted from the start orientation (the tasks start straight down).
        self.pitch = 0.0
        self._R0 = np.asarray(start_pose, float)[:3, :3].copy()
        self.index = 0
        self._dwell = 0.0
        self.finished = False

    def pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = _ry(self.pitch) @ self._R0
        T[:3, 3] = self.pos
        return T

    def act(self) -> np.ndarray:
        before = self.pose()
        if not self.finished:
            wp = self.waypoints[self.index]
            goal = np.asarray(wp.pos, float)
            err = goal - self.pos
            dist = float(np.linalg.norm(err))
            step = wp.speed_mps * self.dt
            self.pos = goal.copy() if dist <= step else self.pos + err * (step / dist)
            dp = wp.pitch - self.pitch
            pstep = wp.pitch_speed_rps * self.dt
            self.pitch = wp.pitch if abs(dp) <= pstep else self.pitch + np.sign(dp) * pstep
            if dist <= step and abs(dp) <= pstep:
                self._dwell += self.dt
                if self._dwell >= wp.dwell_s:
                    self._dwell = 0.0
                    self.index += 1
                    if self.index >= len(self.waypoints):
                        self.finished = True
        return _geometry().pose_delta(before, self.pose())


PRESS_M = 0.0015  # how far below the known surface the experts aim (a light, steady contact:
# about 15 N at the arm's joint stiffness, which keeps the spoon's scoop touching too)
ZIPPER_PRESS_M = 0.001  # the zipper's tooth on its rail (stiffer there: ~30 N at 1 mm)
TURN_PITCH = -0.5  # the spatula's turn: nose up, rad
SCOOP_PITCH = 0.25  # the spoon's scoop: nose down about the leading edge, rad
SLOW_MPS = 0.015  # final approach speed, over the whole range the surface may be in
SLOW_ZONE_M = 0.012  # the slow approach starts this far above the highest possible surface


@dataclass(frozen=True)
class Style:
    """Per-episode variation of the demonstrator (people never repeat a motion exactly):
    speeds scaled, the press depth and the slide length shifted a little."""

    speed: float = 1.0
    press_m: float = 0.0
    reach_m: float = 0.0

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        return cls(
            speed=float(rng.uniform(0.85, 1.15)),
            press_m=float(rng.uniform(-0.0005, 0.0005)),
            reach_m=float(rng.uniform(-0.003, 0.003)),
        )


def spatula_waypoints(
    task: SpatulaTask,
    start: np.ndarray,
    height_error_m: float = 0.0,
    style: Style = Style(),
) -> list[Waypoint]:
    hd = task.hidden
    fz = hd["floor_z"] + height_error_m
    x0, y0, _ = start[:3, 3]
    # Past the pancake's centre, short of the stop.
    x_end = task.center[0] + hd["pancake_dx"] + 0.022 + style.reach_m
    z = fz - PRESS_M - style.press_m
    k = style.speed
    return [
        # Fast to just above the highest possible floor, then slowly until the (known) floor:
        # the slow speed does not depend on the hidden height, so a policy can imitate it and
        # stop on the sound of contact.
        Waypoint((x0, y0, task.floor_range[1] + SLOW_ZONE_M), speed_mps=0.08 * k),
        Waypoint((x0, y0, z), speed_mps=SLOW_MPS * k, dwell_s=0.2),
        Waypoint((x_end, y0, z), speed_mps=0.04 * k),
        Waypoint((x_end, y0, fz + 0.02), pitch=-0.03, speed_mps=0.03 * k),
        Waypoint((x_end - 0.01, y0, fz + 0.10), pitch=-0.03, speed_mps=0.04 * k),
        # The turn: the wrist tips the blade nose-up about its edge while rising; the pancake
        # slides back against the lip and is carried tilted.
        Waypoint(
            (x_end - 0.01, y0, fz + 0.12),
            pitch=TURN_PITCH,
            speed_mps=0.02 * k,
            pitch_speed_rps=0.5 * k,
            dwell_s=0.6,
        ),
    ]


def spoon_waypoints(
    task: SpoonTask,
    start: np.ndarray,
    height_error_m: float = 0.0,
    style: Style = Style(),
) -> list[Waypoint]:
    hd = task.hidden
    bz = hd["bottom_z"] + height_error_m
    x0, y0, _ = start[:3, 3]
    z = bz - PRESS_M - style.press_m
    k = style.speed
    x1 = x0 + 0.06 + style.reach_m
    return [
        # Beside the heap: fast to just above the highest possible bottom, slowly to the bottom.
        Waypoint((x0, y0, task.rim_z - task.depth_range[0] + SLOW_ZONE_M), speed_mps=0.08 * k),
        Waypoint((x0, y0, z), speed_mps=SLOW_MPS * k, dwell_s=0.2),
        # The scoop: tilt nose-down about the leading edge on the bottom (the plate becomes a
        # ramp), drag it through the heap, tip it back while rising (the grains slide against
        # the back wall), lift out above the rim.
        Waypoint((x0, y0, z), pitch=SCOOP_PITCH, speed_mps=0.01 * k, pitch_speed_rps=0.35 * k),
        Waypoint((x1, y0, z), pitch=SCOOP_PITCH, speed_mps=0.02 * k),
        Waypoint((x1, y0, z + 0.008), pitch=SCOOP_PITCH, speed_mps=0.02 * k),
        Waypoint((x1, y0, bz + 0.035), pitch=-0.4, speed_mps=0.03 * k, pitch_speed_rps=0.8 * k),
        Waypoint((x1 - 0.01, y0, task.rim_z + 0.06), pitch=-0.4, speed_mps=0.04 * k, dwell_s=0.6),
    ]


def zipper_waypoints(
    task: ZipperTask,
    start: np.ndarray,
    height_error_m: float = 0.0,
    style: Style = Style(),
) -> list[Waypoint]:
    rz = task.hidden["rail_z"] + height_error_m
    x0, y0, _ = start[:3, 3]
    z = rz - ZIPPER_PRESS_M - style.press_m
    k = style.speed
    x1 = x0 + 0.085 + style.reach_m
    return [
        # Fast to just above the highest possible rail, then slowly through the slider's frame
        # until the tooth is on the (known) rail.
        Waypoint((x0, y0, task.rail_range[1] + SLOW_ZONE_M), speed_mps=0.08 * k),
        Waypoint((x0, y0, z), speed_mps=SLOW_MPS * k, dwell_s=0.2),
        # Drag the slider along: the tooth slides on the rail and pushes the frame.
        Waypoint((x1, y0, z), speed_mps=0.03 * k),
        Waypoint((x1, y0, task.wall_top + 0.02), speed_mps=0.05 * k, dwell_s=0.3),
    ]


def make_expert(task: Task, height_error_m: float = 0.0, *, vary: bool = True) -> WaypointExpert:
    """The expert for the task's current episode (call after `task.reset`).
    `height_error_m` misjudges the hidden surface height by that much (positive: thinks it is
    higher), which is what a policy that cannot sense contact does; tests use it to check that
    the tasks really need the hidden geometry. `vary` draws the episode's `Style` from its seed
    (speeds ±15 %, press ±0.5 mm, reach ±3 mm); False gives the nominal motion."""
    start = task.arm.state().ee_pose
    dt = 1.0 / task.arm.control_rate_hz
    style = Style.sample(np.random.default_rng([task.seed, 4])) if vary else Style()
    if isinstance(task, SpatulaTask):
        return WaypointExpert(spatula_waypoints(task, start, height_error_m, style), start, dt)
    if isinstance(task, SpoonTask):
        return WaypointExpert(spoon_waypoints(task, start, height_error_m, style), start, dt)
    if isinstance(task, ZipperTask):
        return WaypointExpert(zipper_waypoints(task, start, height_error_m, style), start, dt)
    raise TypeError(f"no expert for task {type(task).__name__}")
