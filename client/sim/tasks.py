"""Three contact-rich tasks patterned on the paper's, where contact is hard to see and easy to hear.

* `spatula` (like the paper's flipping): slide a thin spatula under a flat "pancake" lying on the
  floor of a pan, lift it clear of the pan and turn it (tip the blade with the wrist). The pan
  floor's height varies per episode and the pan's walls hide the floor, the blade and the
  pancake's underside from the fixed camera; the pancake's thickness varies too, so its visible
  top does not give the floor away. The blade has to be on the floor to get under the pancake
  (a blade even a few millimetres high pushes it away), while pressing hard is a failure (peak
  force limit): the policy has to feel the floor.
* `spoon` (like scooping): push a scoop down to the bottom of a bowl whose depth varies per
  episode, beside a heap of grains (small spheres), tilt it on the bottom, drag it through the
  heap and carry the grains out; success counts the grains in the scoop above the rim. A scoop
  that stays a few millimetres above the bottom pushes the grains ahead of it.
* `zipper` (like zipping): lower a tooth through a slider's frame onto a rail of hidden height
  and drag the slider along it, the tooth sliding on the rail; a tooth a few millimetres high
  passes over the frame.

Each task has `reset(seed, setting)`, `success()`, `reward()`, `done()`, and train / test visual
settings: colours, table texture, lighting and distractor objects drawn from disjoint ranges,
as in the paper's generalisation tests, and the paper's visibility protocol: in "train" the
container's side facing the camera is glass (the contact is visible), in "test" it is opaque
(the contact is occluded; `Task.occluded_hidden` lists what the test camera cannot see). The
hidden geometry is in `task.hidden` (for the expert and for analysis; never in the
observations).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from client.kinematics import Q_NOMINAL, ik
from client.sim.arm import SimArm, SimClock, SimSensors
from client.sim.audio import AudioModel
from client.sim.mjcf import _fmt, scene_xml, tool_transform
from client.sim.sim import Simulation

SETTINGS = ("train", "test")
# Stiff contacts for the small objects: MuJoCo's default soft contact lets a light object be
# squeezed millimetres deep by the (much heavier) arm, and a thin blade then slices into it.
HARD = 'solref="0.004 1" solimp="0.95 0.99 0.0005"'
CONTROL_RATE_HZ = 30.0
WALLS = ("front", "back", "left", "right")


# --------------------------------------------------------------------------------------------
# Visual settings
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Visuals:
    """Everything the camera sees that does not matter for the task."""

    table_rgb: tuple[float, float, float]
    table_texture: str  # "plain" | "checker"
    container_rgb: tuple[float, float, float]
    object_rgb: tuple[float, float, float]
    tool_rgb: tuple[float, float, float]
    light_pos: tuple[float, float, float]
    light_diffuse: float
    distractors: list[tuple[str, tuple[float, float, float], tuple[float, float, float]]] = field(
        default_factory=list
    )  # (geom type, position, rgb)
    # The paper's visibility protocol: in training the contact is visible to the fixed camera
    # (the container's side facing it is glass), at test it is occluded (opaque, see the tasks).
    contact_visible: bool = False


GLASS_ALPHA = 0.12  # opacity of the container side facing the camera when contact is visible


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    import colorsys

    return tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))


def sample_visuals(rng: np.random.Generator, setting: str, workspace_xy=(0.55, 0.0)) -> Visuals:
    """Train: warm objects, grey-blue containers, plain light-wood table, overhead light, no
    distractors. Test: unseen hues (green/purple objects, red/orange containers), a checker
    table, a low side light at another intensity, and 2-4 distractor objects."""
    if setting not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}")
    u = rng.uniform
    if setting == "train":
        table = _hsv(u(0.07, 0.11), u(0.25, 0.4), u(0.75, 0.85))
        container = _hsv(u(0.55, 0.65), u(0.1, 0.3), u(0.45, 0.6))
        obj = _hsv(u(0.09, 0.14), u(0.5, 0.7), u(0.8, 0.95))
        tool = _hsv(0.0, 0.0, u(0.2, 0.3))
        light = (u(0.4, 0.6), u(-0.2, 0.2), u(1.4, 1.6))
        diffuse = u(0.65, 0.8)
        texture = "plain"
        distractors = []
    else:
        table = _hsv(u(0.0, 1.0), u(0.1, 0.3), u(0.55, 0.7))
        container = _hsv(u(-0.03, 0.06), u(0.6, 0.8), u(0.55, 0.75))
        obj = _hsv(u(0.3, 0.8), u(0.5, 0.7), u(0.55, 0.8))
        tool = _hsv(u(0.0, 1.0), u(0.4, 0.6), u(0.5, 0.7))
        light = (u(0.0, 0.3), u(-0.9, -0.6), u(0.6, 0.9))
        diffuse = u(0.45, 1.0)
        texture = "checker"
        distractors = []
        for _ in range(int(rng.integers(2, 5))):
            kind = str(rng.choice(["box", "cylinder", "sphere"]))
            side = rng.choice([-1.0, 1.0])
            pos = (
                workspace_xy[0] + u(-0.25, 0.25),
                workspace_xy[1] + side * u(0.22, 0.4),
                0.03,
            )
            distractors.append((kind, pos, _hsv(u(0.0, 1.0), u(0.5, 0.9), u(0.4, 0.9))))
    return Visuals(
        table, texture, container, obj, tool, light, diffuse, distractors, setting == "train"
    )


def _rgba(rgb) -> str:
    return _fmt([*rgb, 1.0])


def _common_world(v: Visuals) -> tuple[str, str, str]:
    """(assets, lights, world geoms) shared by both tasks: table, lights, distractors."""
    if v.table_texture == "checker":
        dark = tuple(0.6 * c for c in v.table_rgb)
        assets = (
            f'<texture name="table_tex" type="2d" builtin="checker" width="64" height="64" '
            f'rgb1="{_fmt(v.table_rgb)}" rgb2="{_fmt(dark)}"/>'
            f'<material name="table_mat" texture="table_tex" texrepeat="8 8"/>'
        )
    else:
        assets = f'<material name="table_mat" rgba="{_rgba(v.table_rgb)}"/>'
    lights = (
        f'<light name="key" pos="{_fmt(v.light_pos)}" '
        f'dir="{_fmt(np.array([0.55, 0.0, 0.0]) - np.array(v.light_pos))}" '
        f'diffuse="{_fmt([v.light_diffuse] * 3)}" specular="0.1 0.1 0.1"/>'
    )
    world = [
        '<geom name="table" type="box" size="0.9 0.9 0.02" pos="0.45 0 -0.02" '
        'material="table_mat" friction="0.8 0.005 0.0001"/>'
    ]
    for i, (kind, pos, rgb) in enumerate(v.distractors):
        size = {"box": "0.03 0.03 0.03", "cylinder": "0.03 0.03", "sphere": "0.03"}[kind]
        world.append(
            f'<geom name="distractor{i}" type="{kind}" size="{size}" pos="{_fmt(pos)}" '
            f'rgba="{_rgba(rgb)}" contype="0" conaffinity="0"/>'
        )
    return assets, lights, "\n".join(world)


# --------------------------------------------------------------------------------------------
# Task base
# --------------------------------------------------------------------------------------------
class Task:
    """A simulated task episode: build with options, `reset(seed, setting)` per episode."""

    name = "task"
    occluded_hidden: tuple[str, ...] = ()  # hidden keys the test-setting camera must not see
    max_duration_s = 12.0
    force_limit_n = 60.0  # pressing harder than this breaks the episode (success = False)
    # Low and to the side: the pan's front wall and the bowl's rim hide everything below about
    # 11 cm at the task (the floor, the blade, the pancake, the bowl bottom), as a real
    # third-person camera does; the arm and the tool's upper part stay in view.
    camera_pos = (0.42, -1.5, 0.3)
    camera_target = (0.42, 0.0, 0.22)
    camera_fovy = 45.0

    def __init__(
        self,
        *,
        render_size: tuple[int, int] | None = (480, 640),
        jpeg_quality: int = 90,
        realtime: bool = False,
        audio_model: AudioModel | None = None,
    ) -> None:
        self.render_size = render_size
        self.jpeg_quality = jpeg_quality
        self.realtime = realtime
        self.audio_model = audio_model or AudioModel()
        self.sim: Simulation | None = None
        self.arm: SimArm | None = None
        self.sensors: SimSensors | None = None
        self.clock: SimClock | None = None
        self.hidden: dict = {}
        self.visuals: Visuals | None = None
        self.seed = 0
        self.setting = "train"
        self.peak_force_n = 0.0

    # Subclasses: hidden geometry, world XML, tool XML and TCP, start pose, monitors.
    def _sample_hidden(self, rng: np.random.Generator) -> dict:
        raise NotImplementedError

    def _world_xml(self, v: Visuals) -> str:
        raise NotImplementedError

    def _tool_xml(self, v: Visuals) -> str:
        raise NotImplementedError

    tcp_in_tool: tuple[float, float, float] = (0.0, 0.0, 0.2)

    def start_pose(self) -> np.ndarray:
        raise NotImplementedError

    def safety_config(self):
        """The safety layer's configuration for this task: the defaults, with the contact limits
        just above the force at which the task fails (soft 1.1 x, hard 1.5 x `force_limit_n`),
        so the layer is a backstop that stops a policy winding into the surface but never turns
        an over-pressing episode into a success. With limits under the task's, the layer's
        force limiter did the sensing the audio is there for: a blind policy that pushed down to
        the lowest possible surface succeeded 10/10 on both tasks (docs/sim.md, "Brackets")."""
        from client.safety import SafetyConfig

        limit = float(self.force_limit_n)
        default = SafetyConfig()
        return default.replace(
            max_contact_force_n=1.1 * limit,
            hard_contact_force_n=1.5 * limit,
            robot_collision_force_n=max(default.robot_collision_force_n, 1.5 * limit),
        )

    def _monitor(self, sim: Simulation) -> None:
        self.peak_force_n = max(self.peak_force_n, sim.tool_force_n)

    def reset(self, seed: int, setting: str = "train", *, hidden: dict | None = None) -> None:
        """Start episode `seed` in visual setting `setting` ("train" or "test"). `hidden`
        overrides entries of the sampled hidden geometry (analysis and tests)."""
        if setting not in SETTINGS:
            raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}")
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.close()
        self.seed, self.setting = int(seed), setting
        # Geometry and visuals come from separate streams: the same seed gives the same hidden
        # geometry in both settings, so train/test differ in looks only.
        self.hidden = self._sample_hidden(np.random.default_rng([int(seed), 1]))
        if hidden:
            unknown = sorted(set(hidden) - set(self.hidden))
            if unknown:
                raise ValueError(f"hidden has unknown keys {unknown}; known: {sorted(self.hidden)}")
            self.hidden.update({k: float(v) for k, v in hidden.items()})
            if "depth" in hidden:  # the spoon's bottom follows its depth
                self.hidden["bottom_z"] = float(self.rim_z - self.hidden["depth"])
        self.visuals = sample_visuals(
            np.random.default_rng([int(seed), 2 if setting == "train" else 3]), setting
        )
        assets, lights, common = _common_world(self.visuals)
        h, w = self.render_size if self.render_size is not None else (480, 640)
        xml = scene_xml(
            tool_xml=self._tool_xml(self.visuals),
            world_xml=common + "\n" + self._world_xml(self.visuals),
            assets_xml=assets,
            contact_xml=self._contact_xml(),
            lights_xml=lights,
            camera_pos=self.camera_pos,
            camera_target=self.camera_target,
            camera_fovy=self.camera_fovy,
            render_width=w,
            render_height=h,
        )
        self.sim = Simulation(
            xml,
            tool_tcp=tool_transform(self.tcp_in_tool),
            render_size=self.render_size,
            jpeg_quality=self.jpeg_quality,
            # per-episode microphone chain, ambient and knocks; the setting picks the ambient
            audio_model=self.audio_model.for_episode(int(seed), setting),
            seed=int(seed),
        )
        q0 = ik(self.start_pose(), Q_NOMINAL, tool=self.sim.tool_tcp)
        self.sim.set_arm(q0)
        self.sim.settle(0.3)
        self.peak_force_n = 0.0
        self._on_reset()
        self.sim.step_hooks.append(self._monitor)
        self.clock = SimClock(self.sim, realtime=self.realtime)
        self.arm = SimArm(self.sim, CONTROL_RATE_HZ)
        self.sensors = SimSensors(self.sim, self.clock)

    def _on_reset(self) -> None:
        pass

    def _contact_xml(self) -> str:
        return ""

    def done(self) -> bool:
        return self.sim is not None and self.sim.time >= self.max_duration_s

    def success(self) -> bool:
        raise NotImplementedError

    def reward(self) -> float:
        raise NotImplementedError

    def metrics(self) -> dict:
        return {"peak_force_n": round(self.peak_force_n, 3)}

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
        self.sim = None

    def _body_pos(self, name: str) -> np.ndarray:
        return self.sim.data.body(name).xpos.copy()

    def _touching(self, geom_prefix: str) -> float:
        """Total tool normal force on geoms whose name starts with `geom_prefix`."""
        return sum(
            c.normal_force_n for c in self.sim.tool_contacts if c.other_geom.startswith(geom_prefix)
        )


def _container_walls(
    v: Visuals,
    x0: float,
    x1: float,
    cy: float,
    y: float,
    t: float,
    wt: float,
    cont: str,
    rim_m: float,
) -> list[str]:
    """Four walls of thickness `t` and height `wt` around the inner box x0..x1, cy +- y.

    Visibility protocol: in "train" the wall facing the camera is glass, so the contact is
    visible; in "test" it is opaque, with a visual-only rim of `rim_m` on top (no collision: the
    physics is the same) so that nothing inside (e.g. the stop bar's top at a high floor)
    peeks over it at full resolution."""
    xm, xh = (x0 + x1) / 2, (x1 - x0) / 2
    walls = [
        ("wall_front", xm, cy - y - t, xh + 2 * t, t),
        ("wall_back", xm, cy + y + t, xh + 2 * t, t),
        ("wall_left", x0 - t, cy, t, y),
        ("wall_right", x1 + t, cy, t, y),
    ]
    parts = []
    for name, px, py, sx, sy in walls:
        rgba = cont
        if name == "wall_front" and v.contact_visible:
            rgba = _fmt([*v.container_rgb, GLASS_ALPHA])
        parts.append(
            f'<geom name="{name}" type="box" size="{sx:.4f} {sy:.4f} {wt / 2:.4f}" '
            f'pos="{px:.4f} {py:.4f} {wt / 2:.4f}" rgba="{rgba}"/>'
        )
        if name == "wall_front" and not v.contact_visible and rim_m > 0:
            rh = rim_m / 2
            parts.append(
                f'<geom name="wall_front_rim" type="box" size="{sx:.4f} {sy:.4f} {rh:.4f}" '
                f'pos="{px:.4f} {py:.4f} {wt + rh:.4f}" rgba="{cont}" contype="0" '
                f'conaffinity="0"/>'
            )
    return parts


def _down_pose(p) -> np.ndarray:
    """TCP pose with the tool frame x forward (base x), z down (base -z)."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    T[:3, 3] = p
    return T


# --------------------------------------------------------------------------------------------
# Spatula under a pancake
# --------------------------------------------------------------------------------------------
class SpatulaTask(Task):
    """Slide the spatula under the pancake on a pan floor of hidden height, then lift it."""

    name = "spatula"
    max_duration_s = 14.0
    force_limit_n = 80.0
    floor_range = (0.03, 0.07)  # height of the pan floor (hidden), m
    center = (0.55, 0.0)
    wall_top = 0.125
    inner_x = (-0.24, 0.14)  # relative to center
    inner_y = 0.11
    blade_half = (0.05, 0.04, 0.0025)
    edge_half = 0.004  # half height of the pancake's rounded foot (its bottom edge)
    stop_gap = 0.002
    stop_half_height = 0.02
    test_rim_m = 0.02  # visual-only rim on the front wall in the test setting
    handle_len = 0.2
    lift_needed_m = 0.05  # success: the pancake's underside this far above the floor ...
    turn_needed_rad = float(np.deg2rad(20.0))  # ... and turned (tilted) by at least this
    tcp_in_tool = (0.1, 0.0, 0.2 + 2 * 0.0025)  # front edge of the blade, bottom face
    # Hidden parameters the test-setting camera must not see (tests/test_sim_visibility.py).
    occluded_hidden = (
        "floor_z",
        "pancake_radius",
        "pancake_half_height",
        "pancake_dx",
        "pancake_dy",
    )

    def _sample_hidden(self, rng: np.random.Generator) -> dict:
        return {
            "floor_z": float(rng.uniform(*self.floor_range)),
            "pancake_radius": float(rng.uniform(0.035, 0.042)),
            "pancake_half_height": float(rng.uniform(0.008, 0.012)),
            "pancake_dx": float(rng.uniform(-0.01, 0.01)),
            "pancake_dy": float(rng.uniform(-0.015, 0.015)),
        }

    def _world_xml(self, v: Visuals) -> str:
        hd = self.hidden
        cx, cy = self.center
        fz = hd["floor_z"]
        x0, x1 = cx + self.inner_x[0], cx + self.inner_x[1]
        y = self.inner_y
        t = 0.01
        wt = self.wall_top
        cont = _rgba(v.container_rgb)
        xm, xh = (x0 + x1) / 2, (x1 - x0) / 2
        parts = [
            # The floor slab: its top is the hidden surface.
            f'<geom name="floor" type="box" size="{xh:.4f} {y:.4f} {fz / 2:.5f}" '
            f'pos="{xm:.4f} {cy:.4f} {fz / 2:.5f}" rgba="{cont}" friction="1.0 0.005 0.0001"/>',
        ]
        parts += _container_walls(v, x0, x1, cy, y, t, wt, cont, self.test_rim_m)
        # The pancake: a flat slab on a rounded foot (its bottom edge). A blade that is on
        # the floor meets the rounded edge and wedges under; a blade a few millimetres high hits
        # the vertical side and only pushes it against the stop.
        r, c, e = hd["pancake_radius"], hd["pancake_half_height"], self.edge_half
        px, py = cx + hd["pancake_dx"], cy + hd["pancake_dy"]
        rgba = _rgba(v.object_rgb)
        parts.append(
            f'<body name="pancake" pos="{px:.5f} {py:.5f} {fz + e + 0.0003:.5f}">'
            f'<freejoint name="pancake_free"/>'
            f'<geom name="pancake_foot" type="ellipsoid" size="{r:.4f} {r:.4f} {e:.4f}" '
            f'mass="0.08" rgba="{rgba}" friction="1.0 0.005 0.0001" condim="4" {HARD}/>'
            f'<geom name="pancake" type="box" size="{0.8 * r:.4f} {0.8 * r:.4f} {c:.4f}" '
            f'pos="0 0 {e + c:.4f}" '
            f'mass="0.17" rgba="{rgba}" friction="1.0 0.005 0.0001" condim="4" {HARD}/>'
            f"</body>"
        )
        # The stop: a bar taller than the pancake just beyond it, so it cannot be shoved across
        # the pan or tipped over: a blade that is too high jams it against the bar.
        sx = px + r + self.stop_gap + 0.004
        parts.append(
            f'<geom name="stop" type="box" size="0.004 0.06 {self.stop_half_height:.4f}" '
            f'pos="{sx:.4f} {py:.4f} {fz + self.stop_half_height:.4f}" rgba="{cont}" '
            f'friction="0.15 0.005 0.0001" priority="1" {HARD}/>'
        )
        return "\n".join(parts)

    def _tool_xml(self, v: Visuals) -> str:
        bx, by, bz = self.blade_half
        L = self.handle_len
        rgba = _rgba(v.tool_rgb)
        return (
            # the handle the hand grips (tool contract: a bar through z 0.085-0.11 m)
            f'<geom name="handle" type="capsule" fromto="0 0 0.07 0 0 {L - 0.012:.4f}" '
            f'size="0.008" rgba="{rgba}" contype="0" conaffinity="0"/>'
            f'<geom name="neck" type="box" size="0.006 0.02 0.006" pos="0.004 0 {L - 0.006:.4f}" '
            f'rgba="{rgba}" contype="0" conaffinity="0"/>'
            f'<geom name="lip" type="box" size="0.003 {by} 0.006" pos="0.003 0 {L - 0.006:.4f}" '
            f'rgba="{rgba}" friction="0.1 0.005 0.0001" priority="1"/>'
            f'<geom name="blade" type="box" size="{bx} {by} {bz}" pos="{bx} 0 {L + bz:.4f}" '
            f'rgba="0.75 0.75 0.78 1" friction="0.1 0.005 0.0001" priority="1" condim="4"/>'
            # The leading edge as a capsule: a thin box's edge pushed into a slab resolves the
            # overlap through its thickness (it slices in); a capsule pushes the slab.
            f'<geom name="edge" type="capsule" fromto="{2 * bx} {-by} {L + bz:.4f} {2 * bx} {by} '
            f'{L + bz:.4f}" size="{bz}" rgba="0.75 0.75 0.78 1" friction="0.1 0.005 0.0001" '
            f'priority="1" condim="4"/>'
        )

    def start_pose(self) -> np.ndarray:
        hd = self.hidden
        cx, cy = self.center
        tip_x = cx + hd["pancake_dx"] - hd["pancake_radius"] - 0.05
        return _down_pose((tip_x, cy + hd["pancake_dy"], self.wall_top + 0.03))

    def _on_reset(self) -> None:
        self._start_xy = self._body_pos("pancake")[:2]

    def lift_height(self) -> float:
        """Height of the pancake's underside above the floor (m)."""
        hd = self.hidden
        return float(self._body_pos("pancake")[2] - self.edge_half - hd["floor_z"])

    def on_spatula(self) -> bool:
        """The pancake rests on the blade: touching it, touching no part of the pan."""
        m, d = self.sim.model, self.sim.data
        pan = {m.geom("pancake").id, m.geom("pancake_foot").id}
        blade = {m.geom("blade").id, m.geom("edge").id}
        ground = {m.geom(n).id for n in ("floor", "stop", *(f"wall_{w}" for w in WALLS))}
        touching_blade = touching_floor = False
        for i in range(d.ncon):
            g = {int(d.contact[i].geom1), int(d.contact[i].geom2)}
            if g & pan and g & blade:
                touching_blade = True
            if g & pan and g & ground:
                touching_floor = True
        return touching_blade and not touching_floor

    def pancake_tilt(self) -> float:
        """Angle between the pancake's axis and the vertical, rad (0: lying flat)."""
        z = self.sim.data.body("pancake").xmat.reshape(3, 3)[:, 2]
        return float(np.arccos(np.clip(z[2], -1.0, 1.0)))

    def success(self) -> bool:
        return (
            self.peak_force_n <= self.force_limit_n
            and self.lift_height() >= self.lift_needed_m
            and self.on_spatula()
            and self.pancake_tilt() >= self.turn_needed_rad
        )

    def reward(self) -> float:
        """In [0, 1]: the pancake's lift height (up to `lift_needed_m`, 0.6 of it) and its turn
        (tilt up to `turn_needed_rad`, 0.4) while it rests on the spatula (a quarter of the lift
        part otherwise), halved when the force limit was exceeded."""
        lift = float(np.clip(self.lift_height() / self.lift_needed_m, 0.0, 1.0))
        turn = float(np.clip(self.pancake_tilt() / self.turn_needed_rad, 0.0, 1.0))
        r = 0.6 * lift + 0.4 * turn if self.on_spatula() else 0.15 * lift
        return float(r * (0.5 if self.peak_force_n > self.force_limit_n else 1.0))

    def metrics(self) -> dict:
        return {
            **super().metrics(),
            "lift_height_m": round(self.lift_height(), 4),
            "pancake_tilt_deg": round(float(np.degrees(self.pancake_tilt())), 1),
            "on_spatula": self.on_spatula(),
        }


# --------------------------------------------------------------------------------------------
# Spoon: scoop granular material from the bottom of a bowl of hidden depth
# --------------------------------------------------------------------------------------------
class SpoonTask(Task):
    """Push the scoop to the hidden bottom of the bowl beside a heap of grains, tilt it on the
    bottom, drag it through the heap, tip it back and lift the grains out."""

    name = "spoon"
    max_duration_s = 18.0  # the deepest bowl with the slowest demonstrator takes 16 s
    force_limit_n = 50.0
    depth_range = (0.045, 0.10)  # bowl depth below the rim (hidden), m
    center = (0.55, 0.0)
    rim_z = 0.13
    bowl_radius = 0.09
    n_wall = 16
    handle_len = 0.25
    # The scoop: a plate (tool x 0 .. 2 * half-x, forward) with a rounded leading edge, side
    # walls and a back wall; open at the front and the top.
    scoop_half = (0.02, 0.018, 0.001)
    scoop_wall = 0.009  # wall height above the plate
    tcp_in_tool = (0.04, 0.0, 0.25 + 0.002)  # the leading edge, bottom face
    # The granular material: small spheres in a heap on the bottom, ahead of the scoop.
    grain_radius = 0.003
    grain_grid = (4, 3, 2)  # along x, along y, layers
    heap_x0 = -0.012  # where the heap starts along x, relative to the bowl centre
    carry_needed = 6  # success: at least this many grains in the scoop above the rim
    # The bowl's position (bowl_dx, bowl_dy) is visible by design (its outside); its depth is not.
    occluded_hidden = ("depth",)

    @property
    def n_grains(self) -> int:
        nx, ny, nl = self.grain_grid
        return nx * ny * nl

    def _sample_hidden(self, rng: np.random.Generator) -> dict:
        depth = float(rng.uniform(*self.depth_range))
        return {
            "depth": depth,
            "bottom_z": float(self.rim_z - depth),
            "bowl_dx": float(rng.uniform(-0.01, 0.01)),
            "bowl_dy": float(rng.uniform(-0.01, 0.01)),
        }

    def _bowl_xy(self) -> tuple[float, float]:
        hd = self.hidden
        return self.center[0] + hd["bowl_dx"], self.center[1] + hd["bowl_dy"]

    def _world_xml(self, v: Visuals) -> str:
        hd = self.hidden
        cx, cy = self._bowl_xy()
        bz = hd["bottom_z"]
        R = self.bowl_radius
        cont = _rgba(v.container_rgb)
        parts = [
            # The bottom the tool meets is a box inside the round bottom (box-box contacts are
            # robust; the scoop's plate on MuJoCo's cylinder face once spiked to 3.8 kN). The
            # round bottom is what the camera sees and what holds the grains (collision bit 2,
            # which the grains have and the tool has not).
            f'<geom name="bottom" type="box" size="0.08 0.04 {bz / 2:.5f}" '
            f'pos="{cx:.4f} {cy:.4f} {bz / 2:.5f}" rgba="{cont}" group="3" '
            f'friction="0.8 0.005 0.0001"/>',
            f'<geom name="bottom_round" type="cylinder" size="{R + 0.005:.4f} {bz / 2:.5f}" '
            f'pos="{cx:.4f} {cy:.4f} {bz / 2 - 0.0001:.5f}" rgba="{cont}" contype="2" '
            f'conaffinity="2" friction="0.8 0.005 0.0001"/>',
        ]
        t = 0.008
        half_w = (R + t) * np.tan(np.pi / self.n_wall) + 0.002
        for k in range(self.n_wall):
            a = 2 * np.pi * k / self.n_wall
            px, py = cx + (R + t) * np.cos(a), cy + (R + t) * np.sin(a)
            qw, qz = np.cos(a / 2), np.sin(a / 2)
            # Visibility protocol: in "train" the segments facing the camera are glass, so the
            # bottom, the grains and the scoop on it are visible; in "test" the bowl is opaque.
            rgba = cont
            if v.contact_visible and np.sin(a) < -0.1:
                rgba = _fmt([*v.container_rgb, GLASS_ALPHA])
            parts.append(
                f'<geom name="wall{k}" type="box" size="{t:.4f} {half_w:.4f} {self.rim_z / 2:.4f}" '
                f'pos="{px:.4f} {py:.4f} {self.rim_z / 2:.4f}" quat="{qw:.6f} 0 0 {qz:.6f}" '
                f'rgba="{rgba}"/>'
            )
        # The grains: a heap of layers on the bottom, each layer shifted by half a pitch along
        # x into the grooves of the one below (placed a little low: the settle before the
        # episode lifts them). Rolling friction (condim 6) makes them behave like sand rather
        # than marbles.
        r = self.grain_radius
        nx, ny, nl = self.grain_grid
        pitch = 2 * r + 0.0002
        rgba = _rgba(v.object_rgb)
        x0 = cx + self.heap_x0 + r
        y0 = cy - (ny - 1) * pitch / 2
        k = 0
        for layer in range(nl):
            off = 0.5 * pitch * layer
            z = bz + r + 0.0002 + layer * (2 * r * 0.82)
            for i in range(nx):
                for j in range(ny):
                    px, py = x0 + i * pitch + off, y0 + j * pitch
                    parts.append(
                        f'<body name="grain{k}" pos="{px:.5f} {py:.5f} {z:.5f}">'
                        f'<freejoint/><geom name="grain{k}" type="sphere" size="{r}" '
                        f'mass="0.0005" rgba="{rgba}" condim="6" contype="3" conaffinity="3" '
                        f'friction="0.8 0.005 0.0005"/></body>'
                    )
                    k += 1
        return "\n".join(parts)

    def _tool_xml(self, v: Visuals) -> str:
        L = self.handle_len
        hx, hy, hz = self.scoop_half
        w, h = 0.0015, self.scoop_wall
        rgba = _rgba(v.tool_rgb)
        # priority: the scoop's friction applies to its contacts (grains roll little on it)
        metal = 'rgba="0.78 0.78 0.8 1" friction="0.5 0.005 0.002" priority="1" condim="6"'
        return (
            # the handle the hand grips (tool contract: a bar through z 0.085-0.11 m)
            f'<geom name="handle" type="capsule" fromto="0 0 0.07 0 0 {L - h:.4f}" size="0.008" '
            f'rgba="{rgba}" contype="0" conaffinity="0"/>'
            f'<geom name="scoop" type="box" size="{hx} {hy} {hz}" pos="{hx} 0 {L + hz:.4f}" '
            f"{metal}/>"
            f'<geom name="scoop_edge" type="capsule" fromto="{2 * hx} {-hy} {L + hz:.4f} '
            f'{2 * hx} {hy} {L + hz:.4f}" size="{hz}" {metal}/>'
            f'<geom name="scoop_back" type="box" size="{w} {hy + w} {h / 2}" '
            f'pos="{-w} 0 {L - h / 2:.4f}" {metal}/>'
            f'<geom name="scoop_left" type="box" size="{hx} {w} {h / 2}" '
            f'pos="{hx} {hy + w} {L - h / 2:.4f}" {metal}/>'
            f'<geom name="scoop_right" type="box" size="{hx} {w} {h / 2}" '
            f'pos="{hx} {-hy - w} {L - h / 2:.4f}" {metal}/>'
        )

    def start_pose(self) -> np.ndarray:
        cx, cy = self._bowl_xy()
        return _down_pose((cx - 0.03, cy, self.rim_z + 0.04))

    def _on_reset(self) -> None:
        self.reached_bottom = False
        m = self.sim.model
        self._grain_bodies = [m.body(f"grain{k}").id for k in range(self.n_grains)]

    def _monitor(self, sim: Simulation) -> None:
        super()._monitor(sim)
        if not self.reached_bottom and self._touching("bottom") > 0.2:
            self.reached_bottom = True

    def _in_scoop(self) -> np.ndarray:
        """Which grains are inside the scoop: between its walls, on its plate, below the walls'
        top (in the tool frame, a grain's radius of margin)."""
        tool = self.sim.data.body("tool")
        local = (self.sim.data.xpos[self._grain_bodies] - tool.xpos) @ tool.xmat.reshape(3, 3)
        hx, hy, _ = self.scoop_half
        L, r = self.handle_len, self.grain_radius
        return (
            (local[:, 0] > -r)
            & (local[:, 0] < 2 * hx + r)
            & (np.abs(local[:, 1]) < hy + r)
            & (local[:, 2] < L + r)
            & (local[:, 2] > L - self.scoop_wall - 2 * r)
        )

    def grains_in_scoop(self) -> int:
        return int(self._in_scoop().sum())

    def carried(self) -> int:
        """Grains in the scoop and above the bowl's rim (carried out)."""
        above = self.sim.data.xpos[self._grain_bodies][:, 2] > self.rim_z
        return int((self._in_scoop() & above).sum())

    def lifted_out(self) -> bool:
        return bool(self.sim.tcp_pose()[2, 3] >= self.rim_z + 0.015)

    def success(self) -> bool:
        return self.peak_force_n <= self.force_limit_n and self.carried() >= self.carry_needed

    def reward(self) -> float:
        """In [0, 1]: a quarter for reaching the bottom, three quarters for the grains carried
        out above the rim (up to `carry_needed`), halved when the force limit was exceeded."""
        carried = float(np.clip(self.carried() / self.carry_needed, 0.0, 1.0))
        r = 0.25 * float(self.reached_bottom) + 0.75 * carried
        return float(r * (0.5 if self.peak_force_n > self.force_limit_n else 1.0))

    def metrics(self) -> dict:
        return {
            **super().metrics(),
            "reached_bottom": self.reached_bottom,
            "grains_in_scoop": self.grains_in_scoop(),
            "carried": self.carried(),
            "lifted_out": self.lifted_out(),
        }


# --------------------------------------------------------------------------------------------
# Zipper: hook a slider at a hidden height and drag it along its track
# --------------------------------------------------------------------------------------------
class ZipperTask(Task):
    """Lower the tool's tooth through the slider's frame onto the rail below it (the rail's
    height is hidden), then drag the slider along the rail, the tooth sliding on the rail."""

    name = "zipper"
    max_duration_s = 14.0
    force_limit_n = 60.0
    rail_range = (0.03, 0.07)  # height of the rail's top surface (hidden), m
    center = (0.55, 0.0)
    wall_top = 0.125
    inner_x = (-0.16, 0.16)  # the channel, relative to center
    inner_y = 0.06
    slider_x0 = -0.07  # the slider's start, relative to center
    travel = 0.14  # how far the slider can move along the rail, m
    success_travel_m = 0.06  # success: the slider moved at least this far
    frame_gap = 0.0005  # the slider's frame starts this far above the rail
    frame_height = 0.003  # so a tooth more than gap + height above the rail misses it
    frame_inner = (0.008, 0.012)  # half-size of the frame's opening (x, y)
    frame_wall = 0.004
    tooth_half = (0.003, 0.008, 0.006)
    rod_len = 0.2  # flange to the tooth's top
    test_rim_m = 0.02
    tcp_in_tool = (0.0, 0.0, 0.2 + 2 * 0.006)  # the tooth's bottom face
    # The slider's start position is fixed (known); the rail height is what must be felt.
    occluded_hidden = ("rail_z",)

    def _sample_hidden(self, rng: np.random.Generator) -> dict:
        return {"rail_z": float(rng.uniform(*self.rail_range))}

    def _world_xml(self, v: Visuals) -> str:
        rz = self.hidden["rail_z"]
        cx, cy = self.center
        x0, x1 = cx + self.inner_x[0], cx + self.inner_x[1]
        xm, xh = (x0 + x1) / 2, (x1 - x0) / 2
        y, t, wt = self.inner_y, 0.01, self.wall_top
        cont = _rgba(v.container_rgb)
        parts = [
            # The channel's floor and the rail on it: the rail's top is the hidden surface.
            f'<geom name="channel_floor" type="box" size="{xh:.4f} {y:.4f} {(rz - 0.01) / 2:.5f}" '
            f'pos="{xm:.4f} {cy:.4f} {(rz - 0.01) / 2:.5f}" rgba="{cont}"/>',
            f'<geom name="rail" type="box" size="{xh:.4f} 0.02 0.005" '
            f'pos="{xm:.4f} {cy:.4f} {rz - 0.005:.5f}" rgba="0.55 0.55 0.58 1" '
            f'friction="0.4 0.005 0.0001"/>',
        ]
        parts += _container_walls(v, x0, x1, cy, y, t, wt, cont, self.test_rim_m)
        # The slider: a rectangular frame just above the rail on a slide joint along x, with
        # friction (a zipper's resistance). A tooth that reaches the rail catches the frame's
        # front wall; one more than gap + height above the rail passes over it.
        ix, iy = self.frame_inner
        w = self.frame_wall
        h = self.frame_height / 2
        zc = rz + self.frame_gap + h
        rgba = _rgba(v.object_rgb)
        sx0 = cx + self.slider_x0
        frame = [
            ("slider_front", ix + w / 2, 0.0, w / 2, iy + w),
            ("slider_back", -ix - w / 2, 0.0, w / 2, iy + w),
            ("slider_left", 0.0, iy + w / 2, ix, w / 2),
            ("slider_right", 0.0, -iy - w / 2, ix, w / 2),
        ]
        geoms = "".join(
            f'<geom name="{n}" type="box" size="{hx:.4f} {hy:.4f} {h:.4f}" pos="{px:.4f} '
            f'{py:.4f} 0" rgba="{rgba}" friction="0.4 0.005 0.0001" {HARD}/>'
            for n, px, py, hx, hy in frame
        )
        parts.append(
            f'<body name="slider" pos="{sx0:.4f} {cy:.4f} {zc:.5f}">'
            f'<joint name="slider_x" type="slide" axis="1 0 0" range="0 {self.travel:.3f}" '
            f'frictionloss="4" damping="15"/>'
            f'<inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>'
            f"{geoms}</body>"
        )
        return "\n".join(parts)

    def _contact_xml(self) -> str:
        # the frame rides just above the rail on its joint; it does not rub the rail or floor
        return '<exclude body1="slider" body2="world"/>'

    def _tool_xml(self, v: Visuals) -> str:
        tx, ty, tz = self.tooth_half
        L = self.rod_len
        rgba = _rgba(v.tool_rgb)
        return (
            # the handle the hand grips (tool contract: a bar through z 0.085-0.11 m)
            f'<geom name="handle" type="capsule" fromto="0 0 0.07 0 0 0.15" size="0.008" '
            f'rgba="{rgba}" contype="0" conaffinity="0"/>'
            f'<geom name="rod" type="capsule" fromto="0 0 0.15 0 0 {L:.4f}" size="0.0025" '
            f'rgba="0.75 0.75 0.78 1" contype="0" conaffinity="0"/>'
            f'<geom name="tooth" type="box" size="{tx} {ty} {tz}" pos="0 0 {L + tz:.4f}" '
            f'rgba="0.75 0.75 0.78 1" friction="0.4 0.005 0.0001" priority="1" condim="4"/>'
        )

    def start_pose(self) -> np.ndarray:
        cx, cy = self.center
        return _down_pose((cx + self.slider_x0, cy, self.wall_top + 0.03))

    def travel_m(self) -> float:
        """How far the slider has moved along the rail (m)."""
        return float(self.sim.data.joint("slider_x").qpos[0])

    def _on_reset(self) -> None:
        self.max_travel_m = 0.0
        self.rail_slide_m = 0.0  # the tooth's path sliding on the rail (sustained contact)
        self._last_tcp = self.sim.tcp_pose()[:3, 3].copy()

    def _monitor(self, sim: Simulation) -> None:
        super()._monitor(sim)
        tcp = sim.tcp_pose()[:3, 3]
        if self._touching("rail") > 0.2:
            self.rail_slide_m += float(np.linalg.norm(tcp[:2] - self._last_tcp[:2]))
        self._last_tcp = tcp.copy()

    def success(self) -> bool:
        return self.peak_force_n <= self.force_limit_n and self.travel_m() >= self.success_travel_m

    def reward(self) -> float:
        """In [0, 1]: the slider's travel up to the success distance, halved when the force
        limit was exceeded."""
        r = float(np.clip(self.travel_m() / self.success_travel_m, 0.0, 1.0))
        return float(r * (0.5 if self.peak_force_n > self.force_limit_n else 1.0))

    def metrics(self) -> dict:
        return {
            **super().metrics(),
            "travel_m": round(self.travel_m(), 4),
            "rail_slide_m": round(self.rail_slide_m, 4),
        }


TASKS = {"spatula": SpatulaTask, "spoon": SpoonTask, "zipper": ZipperTask}


def make_task(name: str, **kwargs) -> Task:
    """A task by name (a key of `TASKS`); keyword arguments go to `Task`."""
    if name not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {name!r}")
    return TASKS[name](**kwargs)
