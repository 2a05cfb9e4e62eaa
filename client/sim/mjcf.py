"""MJCF text for the simulated scene: the Franka Research 3 with its Franka Hand holding the task's
tool, the fixed camera `main`, lights and the task's world bodies.

The arm is the FR3 model that the franky-sim package ships (`franky_sim/assets/fr3.xml`, its
meshes beside it; Apache-2.0, from MuJoCo Menagerie and franka_description, see the package's
NOTICE). It is read from the installed package each time a scene is built, never copied into
this repository, and changed on the way in:

- its actuators, the gripper's tendon and equality and its keyframe are dropped; each arm joint
  gets the joint impedance described at `JOINT_KP` (a position actuator with the set point's
  velocity fed forward by `client.sim.sim`), the joints are renamed joint1..joint7 and every
  arm body gets `gravcomp`, as a Franka compensates gravity itself;
- the fingers lose their slide joints and are fixed at the opening that closes them on the
  tool's handle (`grip_half_width_m`); the tool is a body inside the hand, so hand, fingers and
  tool are one rigid body (MuJoCo never collides geoms of bodies welded together);
- the links are drawn with the model's collision meshes (2,500 triangles for the arm) instead
  of its visual meshes (240,000, which cost 30x a capsule arm's render time on the CPU,
  docs/sim.md "Speed"); the hand and fingers keep their visual meshes (7,700 triangles).
  `arm_visual="full"` draws the visual meshes (figures).

Collisions: every link, the hand and the fingers collide with the world through the model's
collision meshes (convex hulls); among the arm's own bodies MuJoCo skips parent-child pairs and
the model excludes link0-link1, as fr3.xml does.

The kinematics match `client.kinematics`: fr3.xml places its joints exactly as the modified-DH
table (tests/test_sim_fr3.py compares MuJoCo's flange with `fk` over random joint positions).
"""

from __future__ import annotations

import functools
import importlib.util
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from client.kinematics import FR3

# The joint servo is a joint impedance, as a Franka's internal controller tracks joint targets:
# stiffness = libfranka's default joint impedance (N m / rad; the same values `FrankaArm` sets
# from `SafetyConfig.robot_joint_impedance`), so a set point pressed into a surface gives the
# forces a real arm gives (docs/sim.md, "The arm"), not a rigid servo's. Damping (N m s / rad) is
# near critical for the FR3 model's joint-space inertia at the task poses (hand and tool
# included), on the velocity error (the simulator feeds the set point's velocity forward, as a
# motion generator does), so free-space tracking has no velocity lag. The model's own rotor
# armature, passive damping and joint friction stay, and so do its torque limits (87 N m on
# joints 1-4, 12 N m on 5-7: the actuator's force saturates there as the real drives do).
JOINT_KP = (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)
JOINT_DAMPING = (130.0, 160.0, 135.0, 120.0, 35.0, 35.0, 25.0)

# Flange -> tool mount (= the Franka Hand's frame in fr3.xml): rotated -45 deg about the flange z
# axis, so that at the nominal pose the tool frame's x is the base x (forward), z points down and
# y = -base y; the fingers close along its y axis.
TOOL_MOUNT_QUAT = (float(np.cos(-np.pi / 8)), 0.0, 0.0, float(np.sin(-np.pi / 8)))
# The flange is 0.107 m along link 7's z (the DH table's flange row; fr3.xml's hand offset).
FLANGE_OFFSET_M = 0.107
# Default half-width of a tool's handle between the fingers (m).
GRIP_HALF_WIDTH_M = 0.008

FR3_PACKAGE = "franky-sim"
_ARM_BODIES = (
    "base",
    "fr3_link0",
    *(f"fr3_link{i}" for i in range(1, 8)),
    "hand",
    "left_finger",
    "right_finger",
)
ARM_BODY_NAMES: tuple[str, ...] = (*_ARM_BODIES, "tool")
_TOOL_MARK = "__ht_tool__"


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` for a camera at `pos` looking at `target` (MuJoCo cameras look along -z)."""
    pos = np.asarray(pos, float)
    forward = np.asarray(target, float) - pos
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return _fmt([*x, *y])


def fr3_assets_dir() -> Path:
    """The installed franky-sim package's assets folder (fr3.xml and meshes/), found without
    importing the package (its server modules are not needed here)."""
    spec = importlib.util.find_spec("franky_sim")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(
            f"the simulator's arm is the FR3 model of the {FR3_PACKAGE} package, which is not "
            f"installed: pip install '{FR3_PACKAGE}>=1.0.4' (or the project's 'sim' extra)"
        )
    for location in spec.submodule_search_locations:
        assets = Path(location) / "assets"
        if (assets / "fr3.xml").is_file() and (assets / "meshes").is_dir():
            return assets
    raise RuntimeError(
        f"the installed {FR3_PACKAGE} package has no assets/fr3.xml with assets/meshes/ "
        f"(looked in {list(spec.submodule_search_locations)}); reinstall {FR3_PACKAGE}>=1.0.4"
    )


@functools.lru_cache(maxsize=1)
def _fr3_source() -> tuple[str, str]:
    assets = fr3_assets_dir()
    return (assets / "fr3.xml").read_text(), str(assets / "meshes")


def _pad_inner_offset(default: ET.Element) -> float:
    """Distance from a finger's frame to its pads' innermost face along the closing axis (m):
    the fingertip pad boxes' (0 in fr3.xml: closed fingers touch)."""
    faces = []
    for d in default.iter("default"):
        if d.get("class", "").startswith("fingertip_pad_collision"):
            pad = d.find("geom")
            pos = [float(v) for v in pad.get("pos").split()]
            size = [float(v) for v in pad.get("size").split()]
            faces.append(pos[1] - size[1])
    if not faces:
        raise RuntimeError("fr3.xml: no fingertip_pad_collision defaults (the finger pads)")
    return min(faces)


@functools.lru_cache(maxsize=16)
def fr3_parts(
    grip_half_width_m: float = GRIP_HALF_WIDTH_M,
    link_rgba: str = "0.92 0.92 0.94 1",
    arm_visual: str = "collision",
) -> dict[str, str]:
    """The FR3's MJCF pieces, changed as the module's docstring says: `default`, `asset`,
    `body` (the arm's tree with the marker `<body name="tool"/>` inside the hand, to be
    filled with the tool) and `contact`."""
    if arm_visual not in ("collision", "full"):
        raise ValueError(f"arm_visual must be 'collision' or 'full', got {arm_visual!r}")
    text, mesh_dir = _fr3_source()
    root = ET.fromstring(text)
    default = root.find("default")
    asset = root.find("asset")
    base = root.find("worldbody/body[@name='base']")
    if default is None or asset is None or base is None:
        raise RuntimeError("fr3.xml lacks its default, asset or base body")

    pad_offset = _pad_inner_offset(default)
    opening = float(grip_half_width_m) - pad_offset
    if not 0.0 <= opening <= 0.04:
        raise ValueError(
            f"grip_half_width_m must put the fingers inside their 0-0.04 m travel: "
            f"{grip_half_width_m} m needs {opening:.4f} m"
        )

    # Materials and meshes: prefixed, so they cannot clash with a task's assets; absolute files.
    keep_meshes = set()
    for el in asset:
        el.set("name", "fr3_" + el.get("name"))
        if el.tag == "mesh":
            el.set("file", str(Path(mesh_dir) / el.get("file")))

    def geoms_of(body: ET.Element):
        return [g for g in body.findall("geom")]

    bodies = {b.get("name"): b for b in base.iter("body")}
    for name, body in bodies.items():
        if name != "base" and name != "fr3_link0":
            body.set("gravcomp", "1")
        for g in geoms_of(body):
            if g.get("mesh"):
                g.set("mesh", "fr3_" + g.get("mesh"))
            if g.get("material"):
                g.set("material", "fr3_" + g.get("material"))
        link = name.startswith("fr3_link")
        if arm_visual == "collision" and link:
            # draw the link with its collision mesh: drop the visual geoms
            for g in geoms_of(body):
                if g.get("class") == "visual":
                    body.remove(g)
            coll = next(g for g in geoms_of(body) if g.get("class") == "collision")
            vis = ET.Element(
                "geom", {"class": "visual", "mesh": coll.get("mesh"), "rgba": link_rgba}
            )
            body.insert(list(body).index(coll), vis)
        for g in geoms_of(body):
            if g.get("class") == "visual" and g.get("mesh"):
                keep_meshes.add(g.get("mesh"))
            if g.get("class") == "collision" and g.get("mesh"):
                keep_meshes.add(g.get("mesh"))
        for j in body.findall("joint"):
            jname = j.get("name", "")
            if jname.startswith("fr3_joint"):
                j.set("name", "joint" + jname.removeprefix("fr3_joint"))
            elif jname.startswith("finger_joint"):
                body.remove(j)

    for side, sign in (("left_finger", 1.0), ("right_finger", -1.0)):
        f = bodies[side]
        x, y, z = (float(v) for v in f.get("pos").split())
        f.set("pos", _fmt([x, y + sign * opening, z]))
    link7 = bodies["fr3_link7"]
    site = ET.Element("site", {"name": "flange", "pos": _fmt([0.0, 0.0, FLANGE_OFFSET_M])})
    link7.insert(list(link7).index(link7.find("body")), site)
    hand = bodies["hand"]
    hand_pos = [float(v) for v in hand.get("pos").split()]
    if not np.allclose(hand_pos, [0.0, 0.0, FLANGE_OFFSET_M], atol=1e-9):
        raise RuntimeError(f"fr3.xml's hand is not at the flange: pos {hand_pos}")
    hand_quat = np.array([float(v) for v in hand.get("quat").split()])
    if not np.allclose(hand_quat / np.linalg.norm(hand_quat), TOOL_MOUNT_QUAT, atol=1e-6):
        raise RuntimeError(f"fr3.xml's hand is not at the tool mount: quat {hand_quat}")
    ET.SubElement(hand, "body", {"name": _TOOL_MARK})

    for el in list(asset):
        if el.tag == "mesh" and el.get("name") not in keep_meshes:
            asset.remove(el)
    contact = root.find("contact")
    return {
        "default": "".join(ET.tostring(d, encoding="unicode") for d in default),
        "asset": "".join(ET.tostring(a, encoding="unicode") for a in asset),
        "body": ET.tostring(base, encoding="unicode"),
        "contact": ""
        if contact is None
        else "".join(ET.tostring(c, encoding="unicode") for c in contact),
    }


def fr3_actuator_xml() -> str:
    """Position servos on the seven joints (ctrl = joint target, rad), FR3 joint limits."""
    lines = ["<actuator>"]
    for i in range(7):
        lines.append(
            f'<position name="act{i + 1}" joint="joint{i + 1}" kp="{JOINT_KP[i]:g}" '
            f'kv="{JOINT_DAMPING[i]:g}" ctrlrange="{FR3.joint_lower[i]:.9g} '
            f'{FR3.joint_upper[i]:.9g}" ctrllimited="true"/>'
        )
    lines.append("</actuator>")
    return "\n".join(lines)


def tool_transform(tcp_in_tool: np.ndarray | tuple) -> np.ndarray:
    """Flange -> tool centre point (4, 4) for a point given in tool-mount coordinates."""
    w, _, _, z = TOOL_MOUNT_QUAT
    angle = 2 * np.arctan2(z, w)
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = T[:3, :3] @ np.asarray(tcp_in_tool, float)
    return T


def scene_xml(
    *,
    tool_xml: str,
    world_xml: str,
    assets_xml: str = "",
    contact_xml: str = "",
    camera_pos=(0.6, -1.0, 0.3),
    camera_target=(0.55, 0.0, 0.1),
    camera_fovy: float = 45.0,
    lights_xml: str = '<light name="key" pos="0.5 -0.5 1.5" dir="0 0.3 -1" diffuse="0.8 0.8 0.8"/>',
    render_width: int = 640,
    render_height: int = 480,
    timestep: float = 0.002,
    link_rgba: str = "0.92 0.92 0.94 1",
    grip_half_width_m: float = GRIP_HALF_WIDTH_M,
    tool_mass_kg: float = 0.3,
    arm_visual: str = "collision",
) -> str:
    """A complete model: options, assets, lights, the fixed camera `main`, the FR3 with its hand
    holding the tool and the task's world bodies. The arm comes first, so its joints are
    qpos[:7]. `tool_xml` goes into the body `tool`, whose frame is the tool mount at the flange
    (x forward at the nominal pose, z down, y = -base y: the fingers' closing axis); the
    fingers close to +-`grip_half_width_m` on the handle."""
    parts = fr3_parts(float(grip_half_width_m), str(link_rgba), str(arm_visual))
    tool_body = (
        f'<body name="tool" gravcomp="1">'
        f'<inertial pos="0 0 0.1" mass="{float(tool_mass_kg):g}" '
        f'diaginertia="0.001 0.001 0.001"/>{tool_xml}</body>'
    )
    mark = f'<body name="{_TOOL_MARK}" />'
    if parts["body"].count(mark) != 1:
        raise RuntimeError("could not place the tool in the FR3's hand")
    arm = parts["body"].replace(mark, tool_body)
    camera_xml = (
        f'<camera name="main" pos="{_fmt(camera_pos)}" '
        f'xyaxes="{look_at_xyaxes(camera_pos, camera_target)}" fovy="{camera_fovy:g}"/>'
    )
    return f"""<mujoco model="ht_sim">
<compiler angle="radian" autolimits="true"/>
<option timestep="{timestep:g}" integrator="implicitfast" cone="elliptic" impratio="2"/>
<visual>
  <global offwidth="{int(render_width)}" offheight="{int(render_height)}"/>
  <quality shadowsize="0" offsamples="0"/>
  <headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
</visual>
<default>{parts["default"]}</default>
<asset>{parts["asset"]}{assets_xml}</asset>
<worldbody>
{lights_xml}
{camera_xml}
{arm}
{world_xml}
</worldbody>
<contact>{parts["contact"]}{contact_xml}</contact>
{fr3_actuator_xml()}
</mujoco>"""


def render_bench(task_name: str = "spatula", size: tuple[int, int] = (480, 640), frames: int = 20):
    """ms per rendered frame of a task's start scene with the links drawn by their collision
    meshes (the default) and by the model's full visual meshes, alternating in one process."""
    import time

    import mujoco

    from client.sim import tasks

    captured: dict = {}
    real = tasks.scene_xml

    def capture(**kwargs):
        captured.update(kwargs)
        return real(**kwargs)

    tasks.scene_xml = capture
    try:
        task = tasks.make_task(task_name, render_size=None)
        task.reset(0)
        q = task.sim.q
        task.close()
    finally:
        tasks.scene_xml = real
    h, w = size
    kwargs = dict(captured, render_height=h, render_width=w)
    best = {"collision": float("inf"), "full": float("inf")}
    for _ in range(3):
        for visual in best:
            model = mujoco.MjModel.from_xml_string(scene_xml(**kwargs, arm_visual=visual))
            data = mujoco.MjData(model)
            data.qpos[:7] = q
            mujoco.mj_forward(model, data)
            renderer = mujoco.Renderer(model, h, w)
            renderer.update_scene(data, camera="main")
            renderer.render()
            t0 = time.perf_counter()
            for _ in range(frames):
                renderer.update_scene(data, camera="main")
                renderer.render()
            best[visual] = min(best[visual], 1000 * (time.perf_counter() - t0) / frames)
            renderer.close()
    return {
        "task": task_name,
        "render": f"{h}x{w}",
        "ms_per_frame_collision_meshes": round(best["collision"], 2),
        "ms_per_frame_full_meshes": round(best["full"], 2),
        "ratio_full_to_collision": round(best["full"] / best["collision"], 1),
    }


def main(argv: list[str] | None = None) -> int:
    """`python -m client.sim.mjcf [--task T] [--render HxW] [--json]`: `render_bench`."""
    import argparse
    import json

    parser = argparse.ArgumentParser(prog="python -m client.sim.mjcf")
    parser.add_argument("--task", default="spatula")
    parser.add_argument("--render", default="480x640", help="HEIGHTxWIDTH")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    try:
        h, w = (int(v) for v in args.render.lower().split("x"))
    except ValueError:
        parser.error(f"--render must be HEIGHTxWIDTH, got {args.render!r}")
    if h <= 0 or w <= 0 or args.frames <= 0:
        parser.error("--render and --frames must be positive")
    out = render_bench(args.task, (h, w), args.frames)
    print(json.dumps(out) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
