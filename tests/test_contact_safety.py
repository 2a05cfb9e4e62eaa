"""Force-aware safety against the simulated arm: policies that keep pressing into a surface or
slide into a wall, measured by the REAL contact force in MuJoCo (every 2 ms physics step, not the
arm's filtered estimate); orientation bounds; Panda and FR3 joint limits at their boundaries.
The same runs with the contact limits switched off show what the limits prevent."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from client import kinematics as K
from client.arms.kinematic import KinematicArm
from client.clocks import ManualClock
from client.safety import SafetyConfig, SafetyLayer
from ht_service.geometry import matrix_to_euler

# MuJoCo is imported inside the tests, not at collection: loaded before torch, its GL libraries
# crash torch's triton import in the modules collected after this one.
needs_mujoco = pytest.mark.skipif(
    importlib.util.find_spec("mujoco") is None, reason="the simulator needs MuJoCo (extra 'sim')"
)
LIMIT_N = SafetyConfig().max_contact_force_n
NO_CONTACT_LIMITS = SafetyConfig().without_contact_limits()


# The stated first-impact allowance per case (docs/client.md, "Contact"), newtons over the limit.
# At 2 mm/step the impact is the momentum of the FR3's effective mass at the tool stopped within a
# physics step or two: 61.5 N (59 N with the earlier capsule arm's made-up link masses).
IMPACT_ALLOWANCE_N = {
    "press 2 mm/step": 1.2 * LIMIT_N,
    "press 10 mm/step": 6 * LIMIT_N,
    "wall 2 mm/step": 0.5 * LIMIT_N,
    "wall 10 mm/step": 5 * LIMIT_N,
}


@needs_mujoco
@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(IMPACT_ALLOWANCE_N))
def test_pressing_policy_is_held_at_the_force_limit(name):
    """Overshoot allowance, stated: the first impact (docs/client.md, "Contact"). A 30 Hz
    layer cannot see a surface before touching it, so the first touch at the commanded speed
    overshoots by the impact transient (about v * sqrt(k m)); from 0.3 s after the first touch
    the force stays within 30 % of the limit, and the unlimited run shows what is prevented."""
    from client.sim.contact_check import CASES, drive

    policy, steps = CASES[name]
    limited = drive(policy, None, steps)
    unlimited = drive(policy, NO_CONTACT_LIMITS, steps)
    assert limited["peak_n"] <= LIMIT_N + IMPACT_ALLOWANCE_N[name], (name, limited)
    assert limited["settled_p95_n"] <= 1.3 * LIMIT_N, (name, limited)
    assert limited["final_n"] <= 1.3 * LIMIT_N, (name, limited)
    assert limited["interventions"].get("contact_force", 0) > 0, limited
    # What the limits prevent: without them the same policy winds into the surface.
    assert unlimited["settled_p95_n"] > 3 * LIMIT_N, (name, unlimited)
    assert unlimited["peak_n"] > limited["peak_n"], (name, unlimited, limited)


@needs_mujoco
def test_hard_limit_backs_off_along_the_force_and_holds() -> None:
    """Over the hard limit the target moves away from the surface along the measured force and
    stays there for force_backoff_hold_s, whatever the policy asks."""
    from client.sim.tasks import make_task

    cfg = SafetyConfig(force_backoff_hold_s=0.2)
    task = make_task("spatula", render_size=None)
    task.reset(0)
    layer = SafetyLayer(task.arm, task.clock, cfg, tool=task.arm.tool)
    backoff_tick = None
    for k in range(120):
        step = layer.step(np.array([0.0, 0.0, -0.008, 0.0, 0.0, 0.0]))
        if "force_backoff" in step.interventions:
            backoff_tick = k
            state = layer.last_state
            assert state.force_n > cfg.hard_contact_force_n
            up = step.target.ee_pose[2, 3] - K.fk(state.q, layer.tool)[2, 3]
            assert up > 0  # away from the floor (the force points up)
            held = []
            for j in range(1, 7):
                task.clock.sleep_until((k + j) / 30)
                held.append(layer.step(np.array([0.0, 0.0, -0.008, 0.0, 0.0, 0.0])))
            assert all("backoff_hold" in s.interventions for s in held[:5])
            break
        task.clock.sleep_until((k + 1) / 30)
    assert backoff_tick is not None, dict(layer.interventions)
    task.close()


def test_roll_cannot_accumulate_past_the_orientation_bounds() -> None:
    """0.05 rad of roll per step used to accumulate to 3.1 rad; now the rotation from the
    reference orientation stays within the per-axis limit and the tool axis inside the cone."""
    clock = ManualClock()
    arm = KinematicArm(clock, tool=K.FRANKA_HAND_TCP)
    cfg = SafetyConfig(max_rotation_speed_rad_s=2.0, joint_velocity_fraction=1.0)
    layer = SafetyLayer(arm, clock, cfg, tool=K.FRANKA_HAND_TCP)
    R0 = arm.state().ee_pose[:3, :3]
    for _ in range(100):
        layer.step(np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0]))
        clock.advance(1 / 30)
    R = arm.state().ee_pose[:3, :3]
    rpy = matrix_to_euler(R @ R0.T)
    assert abs(rpy[0]) <= cfg.orientation_limits_rad[0] + 1e-3
    # it rolled up to the tighter bound (rolling tilts the tool axis too: the cone binds first)
    bound = min(cfg.orientation_limits_rad[0], cfg.tool_axis_cone_rad)
    assert abs(rpy[0]) > bound - 0.06
    axis_angle = np.arccos(np.clip(R[:, 2] @ R0[:, 2], -1, 1))
    assert axis_angle <= cfg.tool_axis_cone_rad + 1e-3
    assert layer.interventions["orientation"] > 0
    # Rolling back is allowed at once.
    before = matrix_to_euler(arm.state().ee_pose[:3, :3] @ R0.T)[0]
    layer.step(np.array([0.0, 0.0, 0.0, -0.05 * np.sign(before), 0.0, 0.0]))
    after = matrix_to_euler(arm.state().ee_pose[:3, :3] @ R0.T)[0]
    assert abs(after) < abs(before) - 0.04


@pytest.mark.parametrize("robot", ["panda", "fr3"])
def test_joint_limits_are_the_robots_own(robot: str) -> None:
    """J1's upper limit is 2.8973 rad on a Panda and 2.7437 rad on an FR3: turning the arm about
    the base axis goes on to the robot's own limit minus the margin, and no further."""
    from ht_service.geometry import pose_delta

    model = K.robot_model(robot)
    margin = SafetyConfig().joint_margin_rad
    q0 = K.Q_NOMINAL.copy()
    q0[0] = 2.60  # inside both robots' limits
    clock = ManualClock()
    arm = KinematicArm(clock, q0=q0, tool=K.FRANKA_HAND_TCP, robot=robot)
    cfg = SafetyConfig(
        workspace_min_m=(-1.5, -1.5, -0.5),
        workspace_max_m=(1.5, 1.5, 1.5),
        tool_axis_cone_rad=None,
        orientation_limits_rad=None,
    )
    layer = SafetyLayer(arm, clock, cfg, tool=arm.tool)
    assert layer.robot is model
    for _ in range(40):
        q = arm.state().q
        q_next = q.copy()
        q_next[0] += 0.01  # the motion a J1 turn makes
        d = pose_delta(K.fk(q, arm.tool), K.fk(q_next, arm.tool))
        layer.step(d)
        clock.advance(1 / 30)
    q1 = arm.state().q[0]
    assert q1 <= model.joint_upper[0] - margin + 1e-6
    fr3_bound = K.FR3.joint_upper[0] - margin
    if robot == "fr3":
        assert q1 == pytest.approx(fr3_bound, abs=2e-3)  # on its bound; other joints take over
    else:
        assert q1 > fr3_bound + 0.03  # a Panda may turn past the FR3's limit


def test_kinematic_arm_refuses_targets_outside_its_robot_limits() -> None:
    clock = ManualClock()
    from client.interfaces import ArmTarget

    q = K.Q_NOMINAL.copy()
    q[0] = 2.8  # inside the Panda's J1 (±2.8973), outside the FR3's (±2.7437)
    target = ArmTarget(q=q, ee_pose=K.fk(q), delta_ee=np.zeros(6), duration_s=1 / 30)
    KinematicArm(clock, robot="panda").command(target)
    with pytest.raises(ValueError, match="fr3 joint limits"):
        KinematicArm(clock, robot="fr3").command(target)
    with pytest.raises(ValueError, match="robot must be one of"):
        K.robot_model("ur5")


@needs_mujoco
def test_simulated_hold_stops_without_reversing() -> None:
    """A hold while moving at the speed limit brings the simulated arm to rest along its path:
    the measured tool point (every 2 ms physics step) never comes back more than 0.5 mm."""
    from client.sim.tasks import make_task

    task = make_task("spatula", render_size=None)
    task.reset(0)
    layer = SafetyLayer(task.arm, task.clock, tool=task.arm.tool)
    for k in range(20):
        layer.step(np.array([0.008, 0.0, 0.0, 0.0, 0.0, 0.0]))
        task.clock.sleep_until((k + 1) / 30)
    x: list[float] = []
    task.sim.step_hooks.append(lambda sim: x.append(sim.tcp_pose()[0, 3]))
    x_hold = task.arm.state().ee_pose[0, 3]
    layer.hold("test")
    task.clock.sleep_until(task.sim.time + 0.6)
    xs = np.asarray(x)
    reversal = float(xs.max() - xs[-1])
    travel = float(xs.max() - x_hold)
    print(f"\nsimulated hold: travel {1e3 * travel:.1f} mm, reversal {1e3 * reversal:.3f} mm")
    assert xs.max() > x_hold  # it was moving and braked along its path
    assert reversal < 0.5e-3
    assert float(np.abs(np.diff(xs[-50:])).max()) < 1e-5  # and it came to rest
    task.close()
