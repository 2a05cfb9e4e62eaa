"""Brackets for the learned policies (client/sim/brackets.py): the audio-only scripted oracle
(decides it has touched from the decoded audio alone) succeeds often, in both settings; the
blind scripted policy (the expert with a guess of the hidden height) mostly fails, with the
task's own safety limits: they sit above the task's failure force, so the force limiter cannot
do the sensing for it (with limits under the task's, pushing down to the lowest possible surface
succeeded 10/10, docs/sim.md)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before MuJoCo is first imported
pytest.importorskip("mujoco")

# Episodes per check: the spoon's grains make its episodes several times dearer than the others'.
N = {"spatula": 6, "spoon": 3, "zipper": 6}


@pytest.mark.parametrize(
    ("name", "setting"), [("spatula", "train"), ("spoon", "test"), ("zipper", "test")]
)
def test_audio_only_oracle_succeeds_often(name, setting):
    from client.sim.brackets import run_bracket_episode
    from client.sim.tasks import make_task

    n = N[name]
    task = make_task(name, render_size=None)
    try:
        results = [run_bracket_episode(task, s, setting, "oracle") for s in range(n)]
    finally:
        task.close()
    ok = sum(r.success for r in results)
    assert ok >= n - 1, [r.to_dict() for r in results if not r.success]
    heard = [r for r in results if r.metrics["belief_z"] is not None]
    assert all(abs(r.metrics["belief_z"] - r.metrics["true_z"]) < 0.001 for r in heard)


@pytest.mark.parametrize("guess", ["mid", "lowest"])
@pytest.mark.parametrize("name", ["spatula", "spoon", "zipper"])
def test_blind_guess_mostly_fails(name, guess):
    from client.sim.brackets import height_range, run_bracket_episode
    from client.sim.tasks import make_task

    n = N[name]
    task = make_task(name, render_size=None)
    try:
        task.reset(0)
        z = None if guess == "mid" else height_range(task)[0]  # push down to the lowest surface
        # Pushing down to the lowest surface has pressed (or not) by 7 s; success needs the peak
        # force to stay under the task's limit, so an episode over it by then cannot succeed.
        duration = None if guess == "mid" else 7.0
        results = [
            run_bracket_episode(task, s, "train", "blind", blind_guess_z=z, duration_s=duration)
            for s in range(n)
        ]
    finally:
        task.close()
    assert sum(r.success for r in results) <= n // 3, [r.to_dict() for r in results]
    if guess == "lowest":
        over = [r.metrics["peak_force_n"] > task.force_limit_n for r in results]
        assert sum(over) >= n - n // 3, [r.to_dict() for r in results]


def test_bracket_arguments_are_checked():
    from client.sim.brackets import run_bracket_episode
    from client.sim.tasks import make_task

    with pytest.raises(ValueError, match="bracket"):
        run_bracket_episode(make_task("spoon", render_size=None), 0, "train", "psychic")
