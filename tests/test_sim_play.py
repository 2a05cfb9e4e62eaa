"""`ht sim play`: unlabelled exploratory episodes in the ordinary episode format, whose guarded
strokes find the hidden surface by the measured force (real MuJoCo, real episode files)."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_play_episode_touches_and_records(tmp_path) -> None:
    # MuJoCo inside the test: its GL libraries loaded before torch's crash it
    pytest.importorskip("mujoco")
    from client.sim.play import PlayConfig, run_play_episode
    from client.sim.tasks import make_task
    from ht_service.episodes import EpisodeReader, validate_folder

    task = make_task("spoon", render_size=(48, 64))
    cfg = PlayConfig(duration_frac=(0.4, 0.4), air_p=0.0)
    try:
        out = run_play_episode(task, 3, out_path=tmp_path / "p.h5", cfg=cfg)
    finally:
        task.close()
    assert out["contacts"] >= 1 and out["strokes"] >= out["contacts"]
    [result] = validate_folder(tmp_path)
    assert result.ok, result.error
    with EpisodeReader(tmp_path / "p.h5") as r:
        md = r.meta["metadata"]
        assert md["play"] is True and md["controller"] == "client.sim.play"
        assert r.meta["success"] is None  # no success is claimed for play
        assert r.n_steps == out["steps"] and r.n_frames > 0.9 * r.n_steps
        assert r.n_audio_samples > 0.9 * out["steps"] / 30.0 * r.meta["audio_rate_hz"]
        acts = r.actions
        wrench = r.wrench
    # the arm moved, and down far enough to press on the bowl's bottom: the recorded force passed
    # the lowest guard threshold while it was descending
    assert np.abs(acts[:, 2]).max() > 1e-4
    force = np.linalg.norm(wrench[:, :3], axis=1)
    assert force.max() > cfg.contact_force_n[0]


def test_play_cli_parses(tmp_path) -> None:
    from ht_service.cli import build_parser

    args = build_parser().parse_args(
        ["sim", "play", "--task", "spoon", "-n", "2", "--out", str(tmp_path), "--seed", "5"]
    )
    assert (args.n, args.seed, args.render) == (2, 5, (240, 320))
    assert json.dumps({"task": args.task}) == '{"task": "spoon"}'
