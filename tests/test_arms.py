"""The Franka adapter end to end against franky-sim: franky-control talks the libfranka network
protocol to a simulated FR3 on a loopback address, exactly as to a real robot. Skipped when the
`franka` extra (franky-control, franky-sim) is not installed."""

from __future__ import annotations

import gc
import time

import numpy as np
import pytest

franky = pytest.importorskip("franky", reason="franky-control not installed (extra 'franka')")
franky_sim = pytest.importorskip("franky_sim", reason="franky-sim not installed (extra 'franka')")

from client import kinematics as K  # noqa: E402
from client.arms.franka import FrankaArm, FrankaError  # noqa: E402
from client.clocks import WallClock  # noqa: E402
from client.interfaces import ArmTarget  # noqa: E402
from client.safety import SafetyConfig, SafetyLayer, SafetyStopError  # noqa: E402


@pytest.fixture(scope="module")
def sim_host():
    from franky_sim.mujoco_simulator import MujocoSimulator

    with MujocoSimulator(enable_visualization=False) as sim:
        robot = sim.add_robot()
        with franky_sim.SimulationServer(sim) as server:
            server.run_async()
            yield robot.hostname


@pytest.fixture
def arm(sim_host):
    a = FrankaArm(sim_host, realtime=False, dynamics_factor=0.5)
    yield a
    a.stop()
    del a
    gc.collect()


def _target(q: np.ndarray, pose: np.ndarray) -> ArmTarget:
    return ArmTarget(q=q, ee_pose=pose, delta_ee=np.zeros(6), duration_s=1 / 30)


def test_state_matches_the_dh_model(arm: FrankaArm) -> None:
    st = arm.state()
    assert st.q.shape == (7,) and st.dq.shape == (7,)
    # libfranka's F_T_EE for the Franka Hand: the same flange->TCP the client uses.
    np.testing.assert_allclose(arm.tool, K.FRANKA_HAND_TCP, atol=1e-4)
    # The FR3 shares the Panda's DH table: our FK reproduces the robot's own O_T_EE.
    np.testing.assert_allclose(K.fk(st.q, arm.tool), st.ee_pose, atol=2e-4)


def test_safety_layer_drives_the_arm_at_30_hz(arm: FrankaArm) -> None:
    clock = WallClock()
    layer = SafetyLayer(arm, clock, tool=arm.tool)
    start = arm.state().ee_pose
    t0 = clock.now()
    last = None
    for k in range(15):
        clock.sleep_until(t0 + k / 30)
        step = layer.step(np.array([0.0, 0.0, 0.004, 0.0, 0.0, 0.0]))
        assert not step.refused
        last = step.target
    assert arm.wait_idle(10.0)
    end = arm.state().ee_pose
    # The arm ends on the last checked target, which rose by the sum of the executed deltas.
    np.testing.assert_allclose(end[:3, 3], last.ee_pose[:3, 3], atol=1.5e-3)
    rise = end[2, 3] - start[2, 3]
    assert 0.02 < rise <= 15 * 0.004 + 1.5e-3


@pytest.mark.parametrize("mode", ["cartesian", "delta"])
def test_cartesian_modes_reach_the_target(sim_host, mode: str) -> None:
    a = FrankaArm(sim_host, realtime=False, mode=mode, dynamics_factor=0.5)
    try:
        st = a.state()
        goal = st.ee_pose.copy()
        goal[1, 3] += 0.01
        a.command(_target(st.q, goal))
        assert a.wait_idle(10.0)
        np.testing.assert_allclose(a.state().ee_pose[:3, 3], goal[:3, 3], atol=1.5e-3)
    finally:
        a.stop()
        del a
        gc.collect()


def test_hold_keeps_the_pose(arm: FrankaArm) -> None:
    st = arm.state()
    arm.hold()
    time.sleep(0.3)
    np.testing.assert_allclose(arm.state().q, st.q, atol=2e-3)


def test_recovery_and_clean_stop(arm: FrankaArm) -> None:
    assert arm.recover() is True and not arm.has_errors and arm.recoveries == 1
    clock = WallClock()
    layer = SafetyLayer(arm, clock, SafetyConfig(), tool=arm.tool)
    arm.stop()
    with pytest.raises(FrankaError, match="after stop"):
        arm.command(_target(arm.state().q, arm.state().ee_pose))
    # Through the safety layer the same fault becomes a clean, latched stop.
    with pytest.raises(SafetyStopError):
        layer.step(np.zeros(6))
    assert layer.stopped


def test_bad_arguments(sim_host) -> None:
    with pytest.raises(ValueError, match="mode"):
        FrankaArm(sim_host, mode="torque")
    with pytest.raises(ValueError, match="dynamics_factor"):
        FrankaArm(sim_host, dynamics_factor=0)
