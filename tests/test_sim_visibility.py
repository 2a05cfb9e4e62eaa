"""The paper's visibility protocol at the camera's full resolution (480 x 640): in the test
setting the image does not depend on any occluded hidden parameter, over its whole range and
jointly with the others (at the start pose and at a contact pose the expert reaches, the arm
held at the same joint angles); in the training setting the contact is visible (the container's
side facing the camera is glass). About 40 full-resolution renders (~50 ms each on two cores)."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before MuJoCo is first imported
pytest.importorskip("mujoco")

FULL = (480, 640)
LOOKS_SEED = 4  # the visual setting (colours, light, distractors) shared by all renders


def _ranges(task) -> dict[str, tuple[float, float]]:
    if task.name == "spatula":
        return {
            "floor_z": task.floor_range,
            "pancake_radius": (0.035, 0.042),
            "pancake_half_height": (0.008, 0.012),
            "pancake_dx": (-0.01, 0.01),
            "pancake_dy": (-0.015, 0.015),
        }
    if task.name == "zipper":
        return {"rail_z": task.rail_range}
    return {"depth": task.depth_range}


def _combos(ranges: dict, n_random: int, rng) -> list[dict]:
    """All-low, all-high, low/high alternating, and random joint combinations."""
    keys = list(ranges)
    out = [
        {k: ranges[k][0] for k in keys},
        {k: ranges[k][1] for k in keys},
        {k: ranges[k][i % 2] for i, k in enumerate(keys)},
        {k: ranges[k][(i + 1) % 2] for i, k in enumerate(keys)},
    ]
    out += [{k: float(rng.uniform(*ranges[k])) for k in keys} for _ in range(n_random)]
    return out


def _poses(name: str) -> list[np.ndarray]:
    """Joint angles of the start pose and of a contact pose the expert reaches (seed
    LOOKS_SEED's geometry; the expert pressing on its surface)."""
    from client.sim.expert import make_expert
    from client.sim.runner import make_safety
    from client.sim.tasks import make_task

    task = make_task(name, render_size=None)
    try:
        task.reset(LOOKS_SEED, "test")
        start = task.sim.q
        expert, safety = make_expert(task, vary=False), make_safety(task)
        k, contact = 0, None
        while contact is None and not expert.finished and not task.done():
            safety.step(expert.act())
            k += 1
            task.clock.sleep_until(k / 30)
            if task.sim.tool_force_n > 1.0:
                contact = task.sim.q
        safety.stop("test end")
        assert contact is not None, "the expert never touched"
        return [start, contact]
    finally:
        task.close()


def _render(name: str, setting: str, hidden: dict, q: np.ndarray) -> np.ndarray:
    from client.sim.tasks import make_task

    task = make_task(name, render_size=FULL)
    try:
        task.reset(LOOKS_SEED, setting, hidden=hidden)
        task.sim.set_arm(q)
        return task.sim.render_rgb().astype(np.int16)
    finally:
        task.close()


@pytest.mark.parametrize("name", ["spatula", "spoon", "zipper"])
def test_test_setting_image_does_not_depend_on_occluded_parameters(name):
    from client.sim.tasks import make_task

    task = make_task(name, render_size=None)
    ranges = _ranges(task)
    assert set(ranges) == set(task.occluded_hidden)
    task.reset(0)
    assert set(task.occluded_hidden) <= set(task.hidden)
    poses = _poses(name)
    combos = _combos(ranges, 2 if name == "spatula" else 0, np.random.default_rng(13))
    if len(ranges) == 1:  # one parameter: its ends and three interior points
        ((key, span),) = ranges.items()
        combos = [{key: float(d)} for d in np.linspace(*span, 5)]
    worst = 0
    for q in poses:
        ref = _render(name, "test", combos[0], q)
        for hidden in combos[1:]:
            img = _render(name, "test", hidden, q)
            diff = int(np.abs(img - ref).max())
            worst = max(worst, diff)
            assert diff == 0, (hidden, diff, int((np.abs(img - ref).max(-1) > 0).sum()))
    assert worst == 0


@pytest.mark.parametrize("name", ["spatula", "spoon", "zipper"])
def test_training_setting_shows_the_contact(name):
    """Through the glass side, each occluded parameter changes the training image (its ends,
    the others at the low end), and most of all the hidden height at the contact pose."""
    from client.sim.tasks import make_task

    task = make_task(name, render_size=None)
    ranges = _ranges(task)
    start, contact = _poses(name)
    base = {k: lo for k, (lo, _) in ranges.items()}
    for key, (lo, hi) in ranges.items():
        a = _render(name, "train", {**base, key: lo}, start)
        b = _render(name, "train", {**base, key: hi}, start)
        changed = int((np.abs(a - b).max(-1) > 8).sum())
        assert changed > 100, (key, changed)
    height = {"spatula": "floor_z", "spoon": "depth", "zipper": "rail_z"}[name]
    lo, hi = ranges[height]
    a = _render(name, "train", {**base, height: lo}, contact)
    b = _render(name, "train", {**base, height: hi}, contact)
    assert int((np.abs(a - b).max(-1) > 8).sum()) > 500
