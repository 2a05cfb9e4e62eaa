"""The three simulated tasks do what the paper's tasks ask (client/sim/tasks.py): the spatula
lifts the pancake clear of the pan and turns it, the spoon carries grains out of the bowl (a
tilted touch of the bottom is not enough), the zipper's tooth hooks the hidden slider and drags
it along the rail; success and reward come from physics state, and a demonstrator that misjudges
the hidden height fails. The tools leave room for the Franka Hand's fingers."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before MuJoCo is first imported
pytest.importorskip("mujoco")


def _run(task, seed: int, waypoints=None, height_error_m: float = 0.0):
    """One nominal expert episode (or one along `waypoints`) through the task's safety layer;
    (success, reward, metrics)."""
    from client.sim.expert import WaypointExpert, make_expert
    from client.sim.runner import make_safety

    task.reset(seed, "train")
    if waypoints is None:
        expert = make_expert(task, height_error_m, vary=False)
    else:
        start = task.arm.state().ee_pose
        expert = WaypointExpert(waypoints(task, start), start, 1.0 / task.arm.control_rate_hz)
    safety = make_safety(task)
    k, tail = 0, 0
    try:
        while not task.done() and tail < 15:
            safety.step(expert.act())
            k += 1
            task.clock.sleep_until(k / task.arm.control_rate_hz)
            tail += expert.finished
        reward = task.reward()
        assert 0.0 <= reward <= 1.0
        return task.success(), reward, task.metrics()
    finally:
        safety.stop("test end")


@pytest.fixture(params=["spatula", "spoon", "zipper"])
def task(request):
    from client.sim.tasks import make_task

    t = make_task(request.param, render_size=None)
    yield t
    t.close()


def test_the_tasks_are_registered_and_their_limits_follow_the_failure_force():
    from client.sim.cli import TASK_NAMES
    from client.sim.tasks import TASKS, make_task

    assert tuple(TASKS) == TASK_NAMES == ("spatula", "spoon", "zipper")
    for name in TASKS:
        t = make_task(name, render_size=None)
        t.reset(3)
        assert t.occluded_hidden and set(t.occluded_hidden) <= set(t.hidden)
        cfg = t.safety_config()
        assert cfg.max_contact_force_n == pytest.approx(1.1 * t.force_limit_n)
        assert cfg.hard_contact_force_n == pytest.approx(1.5 * t.force_limit_n)
        t.close()


def test_tools_leave_room_for_the_hand(task):
    """Tool contract: in the tool-mount frame the handle is a bar on the mount's axis through
    z 0.085-0.11 m, as thick as the fingers close (`GRIP_HALF_WIDTH_M`, at most 1 cm); nothing
    else of the tool comes within reach of the hand (z < 0.11 m, bounding spheres)."""
    from client.sim.mjcf import GRIP_HALF_WIDTH_M

    task.reset(0)
    m = task.sim.model
    tool = m.body("tool").id
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == tool]
    names = {m.geom(g).name: g for g in geoms}
    h = names["handle"]
    assert m.geom_type[h] == 3  # mjGEOM_CAPSULE
    radius, half_len = m.geom_size[h][:2]
    x, y, z = m.geom_pos[h]
    assert radius == pytest.approx(GRIP_HALF_WIDTH_M) and radius <= 0.01
    assert abs(x) < 1e-9 and abs(y) < 1e-9
    assert z - half_len <= 0.085 and z + half_len >= 0.11
    for name, g in names.items():
        if name != "handle":
            assert m.geom_pos[g][2] - m.geom_rbound[g] > 0.11, name


def test_spatula_must_lift_and_turn_the_pancake():
    from client.sim.expert import spatula_waypoints
    from client.sim.tasks import make_task

    t = make_task("spatula", render_size=None)
    try:
        ok, reward, m = _run(t, 0)
        assert ok and reward == pytest.approx(1.0), m
        assert m["lift_height_m"] >= t.lift_needed_m and m["on_spatula"]
        assert m["pancake_tilt_deg"] >= np.degrees(t.turn_needed_rad)
        # the same lift without the wrist's turn: on the blade and high, but not turned
        ok, reward, m = _run(t, 0, lambda task, s: spatula_waypoints(task, s)[:-1])
        assert not ok and m["on_spatula"] and m["lift_height_m"] >= t.lift_needed_m, m
        assert m["pancake_tilt_deg"] < 5.0 and 0.6 <= reward < 0.7

        # slid under but raised only 3 cm: not a lift
        def low(task, start):
            slide = spatula_waypoints(task, start)[:3]
            return [*slide, _up(slide, 0.03)]

        ok, reward, m = _run(t, 0, low)
        assert not ok and m["lift_height_m"] < t.lift_needed_m, m
        assert reward < 0.6
    finally:
        t.close()


def _up(waypoints, dz: float):
    """A waypoint `dz` above the last of `waypoints` (same pitch)."""
    from client.sim.expert import Waypoint

    last = waypoints[-1]
    x, y, z = last.pos
    return Waypoint((x, y, z + dz), pitch=last.pitch, speed_mps=0.03, dwell_s=0.5)


def test_spoon_must_carry_grains_out_and_a_tilted_touch_is_not_enough():
    from client.sim.expert import SCOOP_PITCH, Waypoint, spoon_waypoints
    from client.sim.tasks import make_task

    t = make_task("spoon", render_size=None)
    try:
        ok, reward, m = _run(t, 1)
        assert ok and reward == pytest.approx(1.0), m
        assert m["carried"] >= t.carry_needed and m["lifted_out"]

        def touch(task, start):
            # down to the bottom beside the heap, tilt on it, lift out: no drag through the heap
            wps = spoon_waypoints(task, start)
            x, y, _ = wps[1].pos
            return [
                *wps[:3],
                Waypoint((x, y, task.rim_z + 0.06), pitch=SCOOP_PITCH, speed_mps=0.05),
            ]

        ok, reward, m = _run(t, 1, touch)
        assert not ok and m["reached_bottom"] and m["carried"] < t.carry_needed, m
        assert reward < 0.5
    finally:
        t.close()


def test_zipper_hooks_the_slider_and_drags_it_along_the_rail():
    from client.sim.tasks import make_task

    t = make_task("zipper", render_size=None)
    try:
        ok, reward, m = _run(t, 0)
        assert ok and reward == pytest.approx(1.0), m
        assert m["travel_m"] >= t.success_travel_m
        assert m["rail_slide_m"] >= 0.03  # sustained sliding contact: the tooth on the rail
        # 6 mm too high: the tooth passes over the slider's frame, which stays where it was
        ok, reward, m = _run(t, 0, height_error_m=0.006)
        assert not ok and m["travel_m"] < 0.005 and m["peak_force_n"] < 1.0, m
        # 4 mm too deep: the slider moves, but the tooth is pressed into the rail too hard
        ok, reward, m = _run(t, 0, height_error_m=-0.004)
        assert not ok and m["peak_force_n"] > t.force_limit_n and reward <= 0.5, m
    finally:
        t.close()


def test_zipper_expert_succeeds_over_seeds():
    """The demonstrator (with its per-episode style) over several rail heights; tests/test_sim.py
    runs 20 seeds for the other two tasks."""
    from client.sim.runner import run_expert_episode
    from client.sim.tasks import make_task

    t = make_task("zipper", render_size=None)
    try:
        results = [run_expert_episode(t, seed) for seed in range(4)]
    finally:
        t.close()
    assert all(r.success for r in results), [r.to_dict() for r in results]
    assert len({round(r.metrics["travel_m"], 4) for r in results}) > 1
