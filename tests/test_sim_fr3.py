"""The simulated arm is franky-sim's FR3 model with its Franka Hand (client/sim/mjcf.py): its
kinematics equal `client.kinematics` (the FR3 robot model the IK and the safety layer use), the
fingers close on the tool's handle, the links and the hand collide with the world and their
contacts reach the reported wrench, and a set point pressed into a surface gives a Franka's
contact stiffness. Scenes are built here from `scene_xml` (no task), without a camera."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before MuJoCo is first imported
mujoco = pytest.importorskip("mujoco")

from client.kinematics import FR3, Q_NOMINAL, fk, ik  # noqa: E402
from client.sim import mjcf  # noqa: E402
from client.sim.arm import SimArm  # noqa: E402
from client.sim.sim import Simulation  # noqa: E402

TCP_IN_TOOL = (0.0, 0.0, 0.2)
# a handle through the grip zone and a blade below it, in the tool-mount frame
TOOL = (
    '<geom name="handle" type="box" size="0.006 {w:.4f} 0.06" pos="0 0 0.1" '
    'contype="0" conaffinity="0"/>'
    '<geom name="blade" type="box" size="0.03 0.03 0.003" pos="0 0 0.2"/>'
)


def _sim(tool_xml: str = TOOL.format(w=0.008), world_xml: str = "", **kwargs) -> Simulation:
    xml = mjcf.scene_xml(tool_xml=tool_xml, world_xml=world_xml, **kwargs)
    return Simulation(xml, tool_tcp=mjcf.tool_transform(TCP_IN_TOOL), render_size=None)


def _down(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool x forward, z down
    T[:3, 3] = p
    return T


def _ik(sim: Simulation, p) -> np.ndarray:
    return ik(_down(p), Q_NOMINAL, tool=sim.tool_tcp, lower=FR3.joint_lower, upper=FR3.joint_upper)


def test_the_model_is_the_fr3_with_the_fr3_limits_and_the_hand():
    sim = _sim()
    m = sim.model
    assert m.nq == 7 and m.nu == 7  # the fingers are fixed on the handle: no extra joints
    np.testing.assert_allclose(m.jnt_range[:7, 0], FR3.joint_lower, atol=1e-9)
    np.testing.assert_allclose(m.jnt_range[:7, 1], FR3.joint_upper, atol=1e-9)
    np.testing.assert_allclose(m.actuator_ctrlrange[:7], m.jnt_range[:7], atol=1e-9)
    np.testing.assert_allclose(m.actuator_gainprm[:7, 0], mjcf.JOINT_KP)
    bodies = {m.body(i).name for i in range(m.nbody)}
    assert {"hand", "left_finger", "right_finger", "tool", "fr3_link7"} <= bodies
    # the model's link masses (2.9 kg link 1 ... 0.73 kg hand), not made-up ones
    assert m.body("fr3_link1").mass[0] == pytest.approx(2.92747)
    assert m.body("hand").mass[0] == pytest.approx(0.73)
    assert all(m.body_gravcomp[m.body(n).id] == 1.0 for n in ("fr3_link3", "hand", "tool"))
    assert isinstance(SimArm(sim).robot, type(FR3)) and SimArm(sim).robot.name == "fr3"
    sim.close()


def test_flange_hand_and_tool_point_equal_fr3_fk_over_random_joint_positions():
    sim = _sim()
    rng = np.random.default_rng(13)
    d = sim.data
    worst_p, worst_r = 0.0, 0.0
    mount = mjcf.tool_transform((0.0, 0.0, 0.0))
    for _ in range(200):
        q = rng.uniform(FR3.joint_lower, FR3.joint_upper)
        sim.set_arm(q)
        F = fk(q)
        for got, want in (
            (sim.flange_pose(), F),
            (sim.tcp_pose(), fk(q, sim.tool_tcp)),
            (_body_pose(d, "hand"), F @ mount),
            (_body_pose(d, "tool"), F @ mount),
        ):
            worst_p = max(worst_p, float(np.abs(got[:3, 3] - want[:3, 3]).max()))
            worst_r = max(worst_r, float(np.abs(got[:3, :3] - want[:3, :3]).max()))
    assert worst_p < 1e-6 and worst_r < 1e-6, (worst_p, worst_r)
    sim.close()


def _body_pose(d, name: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.body(name).xmat.reshape(3, 3)
    T[:3, 3] = d.body(name).xpos
    return T


@pytest.mark.parametrize("w", [0.008, 0.005])
def test_the_fingers_close_on_the_handle(w):
    sim = _sim(TOOL.format(w=w), grip_half_width_m=w)
    m, d = sim.model, sim.data
    sim.set_arm(Q_NOMINAL)
    handle = m.geom("handle").id
    fromto = np.zeros(6)
    for finger in ("left_finger", "right_finger"):
        pads = [  # the finger's collision geoms (its pads and hull)
            g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body(finger).id and m.geom_contype[g]
        ]
        gaps = [mujoco.mj_geomDistance(m, d, g, handle, 0.05, fromto) for g in pads]
        assert min(gaps) == pytest.approx(0.0, abs=2e-4)  # the pad touches the handle ...
        assert min(gaps) > -2e-4  # ... without sinking into it
    # the fingers sit either side of the handle along the tool-mount y axis
    tool_R = d.body("tool").xmat.reshape(3, 3)
    y = [tool_R.T @ (d.body(f).xpos - d.body("tool").xpos) for f in ("left_finger", "right_finger")]
    assert y[0][1] >= w - 1e-9 and y[1][1] <= -w + 1e-9
    sim.close()


def test_grip_wider_than_the_fingers_travel_is_refused():
    with pytest.raises(ValueError, match="grip_half_width_m"):
        mjcf.scene_xml(tool_xml="", world_xml="", grip_half_width_m=0.06)
    with pytest.raises(ValueError, match="arm_visual"):
        mjcf.scene_xml(tool_xml="", world_xml="", arm_visual="meshes")


def test_missing_franky_sim_is_named(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "franky_sim" else real(name)
    )
    with pytest.raises(RuntimeError, match="franky-sim"):
        mjcf.fr3_assets_dir()


def _contact_generalized_force(m, d) -> np.ndarray:
    """MuJoCo's own joint-space force of all contacts (efc rows of contact type)."""
    contact_types = {
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS),
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL),
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC),
    }
    rows = [i for i in range(d.nefc) if int(d.efc_type[i]) in contact_types]
    J = d.efc_J.reshape(d.nefc, m.nv)[rows]
    return J.T @ d.efc_force[rows]


def _press(sim: Simulation, q_target: np.ndarray, seconds: float) -> None:
    sim.command_q(q_target, 0.5)
    sim.advance_to(sim.time + seconds)


def test_the_hand_collides_and_its_contact_is_the_reported_wrench():
    # no tool geometry: the fingertips come down on a table 1 cm below where the tool point is
    table = '<geom name="table" type="box" size="0.3 0.3 0.02" pos="0.5 0 -0.02"/>'
    sim = _sim(tool_xml="", world_xml=table)
    tip = -(0.2 - 0.112)  # the fingertips end 0.112 m below the flange, the tool point 0.2 m
    sim.set_arm(_ik(sim, (0.5, 0.0, tip + 0.01)))
    sim.settle(0.2)
    _press(sim, _ik(sim, (0.5, 0.0, tip - 0.004)), 1.0)
    assert sim.tool_contacts == [] and sim.tool_force_n == 0.0
    assert sim.robot_contacts
    assert {c.robot_body for c in sim.robot_contacts} <= {"hand", "left_finger", "right_finger"}
    assert all(c.other_geom == "table" for c in sim.robot_contacts)
    f = sim.tool_wrench[:3]
    # the fingers are welded to the tool: the joint-torque estimate gives their force exactly
    assert f[2] == pytest.approx(sim.robot_force_n, rel=0.02) and f[2] > 10.0
    # the same wrench from MuJoCo's constraint forces: J^T w equals the contacts' joint torques
    m, d = sim.model, sim.data
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jp, jr, sim.tcp_pose()[:3, 3], m.body("tool").id)
    jt = np.vstack([jp, jr]).T
    np.testing.assert_allclose(jt @ sim.tool_wrench, _contact_generalized_force(m, d), atol=1e-6)
    sim.close()


def test_a_link_pressed_into_the_world_shows_in_the_wrench_through_the_joint_torques():
    # a block 3 mm beside the elbow (link 4), which joint 1 then turns into
    far = '<geom name="block" type="box" size="0.05 0.05 0.05" pos="-0.17 0.5 0.62"/>'
    sim = _sim(world_xml=far)
    sim.set_arm(Q_NOMINAL)
    m, d = sim.model, sim.data
    gap = mujoco.mj_geomDistance(
        m, d, m.geom("fr3_link4_collision").id, m.geom("block").id, 1.0, np.zeros(6)
    )
    sim.close()
    block = far.replace("0.5 0.62", f"{0.5 - gap + 0.003:.4f} 0.62")
    sim = _sim(world_xml=block)
    sim.set_arm(Q_NOMINAL)
    sim.settle(0.1)
    assert sim.robot_contacts == []
    q = Q_NOMINAL.copy()
    q[0] -= 0.03  # the elbow (behind the base) swings 5 mm towards +y
    _press(sim, q, 1.0)
    assert sim.tool_contacts == [] and sim.tool_force_n == 0.0
    touched = {c.robot_body for c in sim.robot_contacts}
    assert touched and touched <= {"fr3_link3", "fr3_link4"} and sim.robot_force_n > 5.0, touched
    m, d = sim.model, sim.data
    tau = _contact_generalized_force(m, d)[:7]
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jp, jr, sim.tcp_pose()[:3, 3], m.body("tool").id)
    jt = np.vstack([jp, jr]).T[:7]
    np.testing.assert_allclose(sim.tool_wrench, np.linalg.lstsq(jt, tau, rcond=None)[0], atol=1e-6)
    assert np.linalg.norm(sim.tool_wrench[:3]) > 5.0
    # and the arm reports it (filtered, noisy), as the safety layer reads it
    assert np.linalg.norm(SimArm(sim).state().wrench[:3]) > 5.0
    sim.close()


def test_contact_stiffness_is_a_frankas_about_10_kn_per_m_vertically():
    """Set points 2 and 5 mm below a rigid table under the tool's blade, at a task pose."""
    table = '<geom name="table" type="box" size="0.3 0.3 0.02" pos="0.55 0 0.06"/>'
    sim = _sim(world_xml=table)
    top = 0.08 + 0.003  # the blade's half thickness below the tool point
    forces = {}
    for depth in (0.002, 0.005):
        sim.set_arm(_ik(sim, (0.55, 0.0, top + 0.01)))
        sim.settle(0.2)
        _press(sim, _ik(sim, (0.55, 0.0, top - depth)), 1.5)
        forces[depth] = sim.tool_force_n
    k = (forces[0.005] - forces[0.002]) / 0.003
    assert 6e3 < k < 16e3, (forces, k)
    assert 10.0 < forces[0.002] < 40.0
    sim.close()


def test_every_task_starts_with_the_arm_clear_of_the_scene_and_of_itself():
    """No link, hand or finger touches the world or the arm itself at a task's start pose, and
    the task's arm is the FR3 (its IK and safety layer use the FR3's limits)."""
    from client.sim.cli import TASK_NAMES
    from client.sim.tasks import make_task

    for name in TASK_NAMES:
        task = make_task(name, render_size=None)
        try:
            for seed in (0, 1):
                task.reset(seed)
                sim = task.sim
                assert sim.robot_contacts == [], (name, seed, sim.robot_contacts)
                arm = sim._robot_geoms | sim._tool_geoms
                d = sim.data
                inner = [
                    i
                    for i in range(d.ncon)
                    if int(d.contact[i].geom1) in arm and int(d.contact[i].geom2) in arm
                ]
                assert inner == [], (name, seed)
                assert task.arm.robot is FR3
                assert FR3.within_limits(task.arm.state().q)
        finally:
            task.close()
