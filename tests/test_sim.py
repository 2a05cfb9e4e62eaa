"""The MuJoCo simulator: the FR3 (its model: tests/test_sim_fr3.py), the servo, the tasks, the
expert, the synthesised audio and the camera. Small render sizes and no camera where it is not
needed."""

from __future__ import annotations

import io
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before MuJoCo is first imported
mujoco = pytest.importorskip("mujoco")

from client.interfaces import ArmTarget  # noqa: E402
from client.kinematics import FR3, Q_NOMINAL, fk  # noqa: E402
from client.safety import SafetyConfig  # noqa: E402
from client.sim.audio import AudioModel, band_energy, decode_counts  # noqa: E402
from client.sim.expert import make_expert  # noqa: E402
from client.sim.runner import make_safety, run_expert_episode  # noqa: E402
from client.sim.tasks import SpatulaTask, SpoonTask, make_task  # noqa: E402

RATE = 32000


@pytest.fixture(scope="module")
def spatula():
    task = make_task("spatula", render_size=None)
    yield task
    task.close()


@pytest.fixture(scope="module")
def spoon():
    task = make_task("spoon", render_size=None)
    yield task
    task.close()


def test_flange_and_tool_pose_equal_dh_fk_for_random_q(spatula):
    spatula.reset(0)
    sim = spatula.sim
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(FR3.joint_lower, FR3.joint_upper)
        sim.set_arm(q)
        np.testing.assert_allclose(sim.flange_pose(), fk(q), atol=1e-9)
        np.testing.assert_allclose(spatula.arm.state().ee_pose, fk(q, spatula.arm.tool), atol=1e-9)


def test_servo_reaches_a_commanded_joint_target_within_the_period_plus_settling(spatula):
    spatula.reset(1)
    q0 = spatula.arm.state().q
    q1 = q0 + np.array([0.05, -0.04, 0.03, 0.05, -0.05, 0.04, 0.05])
    spatula.arm.command(ArmTarget(q=q1, ee_pose=fk(q1), delta_ee=np.zeros(6), duration_s=0.2))
    spatula.clock.sleep_until(spatula.sim.time + 0.6)
    assert np.max(np.abs(spatula.arm.state().q - q1)) < 2e-3
    spatula.arm.hold()
    spatula.arm.stop()
    with pytest.raises(RuntimeError, match="stopped"):
        spatula.arm.command(ArmTarget(q=q1, ee_pose=fk(q1), delta_ee=np.zeros(6), duration_s=0.1))


def test_sim_arm_rejects_bad_targets(spatula):
    spatula.reset(2)
    q = spatula.arm.state().q
    with pytest.raises(ValueError, match=r"target\.q"):
        spatula.arm.command(
            ArmTarget(q=q[:6], ee_pose=np.eye(4), delta_ee=np.zeros(6), duration_s=0.1)
        )
    with pytest.raises(ValueError, match="duration_s"):
        spatula.arm.command(ArmTarget(q=q, ee_pose=np.eye(4), delta_ee=np.zeros(6), duration_s=0.0))


def test_reset_validates_arguments(spatula):
    with pytest.raises(ValueError, match="setting"):
        spatula.reset(0, "validation")
    with pytest.raises(ValueError, match="seed"):
        spatula.reset(-1)
    with pytest.raises(ValueError, match="task"):
        make_task("flipping")


@pytest.mark.parametrize("name", ["spatula", "spoon"])
def test_expert_succeeds_in_at_least_95_percent_of_episodes(name, spatula, spoon):
    task = spatula if name == "spatula" else spoon
    results = [run_expert_episode(task, seed) for seed in range(20)]
    rate = np.mean([r.success for r in results])
    assert rate >= 0.95, [r.to_dict() for r in results if not r.success]
    assert np.mean([r.reward for r in results]) > 0.8
    # The hidden geometry really varies.
    heights = [r.sim_time_s for r in results]
    assert len(set(heights)) > 1


@pytest.mark.parametrize(
    ("name", "error_m"),
    [("spatula", 0.006), ("spatula", -0.008), ("spoon", 0.006), ("spoon", -0.015)],
)
def test_misjudging_the_hidden_height_fails(name, error_m, spatula, spoon):
    """A policy that cannot sense the contact (an expert off by a few millimetres) fails:
    too high misses or jams, too deep exceeds the task's force limit. With the task's own
    safety limits too (they sit above its failure force, a backstop): the layer limits the
    force but does not turn an over-pressing episode into a success."""
    task = spatula if name == "spatula" else spoon
    no_force_limit = SafetyConfig().without_contact_limits()
    for seed in range(2):
        r = run_expert_episode(task, seed, height_error_m=error_m, safety_config=no_force_limit)
        assert not r.success, r.to_dict()
        limited = run_expert_episode(task, seed, height_error_m=error_m)
        assert not limited.success, limited.to_dict()
        if error_m < 0:
            assert limited.metrics["peak_force_n"] <= r.metrics["peak_force_n"]


def test_same_seed_same_geometry_in_both_settings_different_looks():
    train, test = SpatulaTask(render_size=(48, 64)), SpatulaTask(render_size=(48, 64))
    try:
        train.reset(5, "train")
        test.reset(5, "test")
        assert train.hidden == test.hidden
        assert train.visuals.object_rgb != test.visuals.object_rgb
        assert train.visuals.table_texture == "plain" and test.visuals.table_texture == "checker"
        assert not train.visuals.distractors and 2 <= len(test.visuals.distractors) <= 4
        a, b = train.sim.render_rgb(), test.sim.render_rgb()
        assert a.shape == (48, 64, 3)
        assert np.abs(a.astype(int) - b.astype(int)).mean() > 5
    finally:
        train.close()
        test.close()


def test_hidden_geometry_varies_across_seeds(spatula, spoon):
    floors = set()
    depths = set()
    for seed in range(5):
        floors.add(round(spatula._sample_hidden(np.random.default_rng([seed, 1]))["floor_z"], 4))
        depths.add(round(spoon._sample_hidden(np.random.default_rng([seed, 1]))["depth"], 4))
    assert len(floors) == 5 and len(depths) == 5


def _record(task, seed):
    """Expert episode with per-physics-step tool force/slip and all audio."""
    task.reset(seed)
    expert, safety = make_expert(task), make_safety(task)
    feats = []
    task.sim.step_hooks.append(
        lambda sim: feats.append(
            (
                sim.tool_force_n,
                max([c.slip_speed_mps for c in sim.tool_contacts] or [0]),
                float(np.abs(sim.dq).sum()),
            )
        )
    )
    blocks = []
    k = 0
    while not expert.finished and not task.done():
        safety.step(expert.act())
        k += 1
        task.clock.sleep_until(k / 30)
        blocks += task.sensors.poll().audio
    safety.stop("test end")
    return np.asarray(feats), blocks


def test_audio_blocks_are_contiguous_uint16_four_channel_with_capture_times(spatula):
    feats, blocks = _record(spatula, 3)
    assert blocks and all(b.samples.dtype == np.uint16 and b.samples.shape[1] == 4 for b in blocks)
    idx = 0
    for b in blocks:
        assert b.first_sample_index == idx
        # the audio clock is offset (0-4 ms), drifts (<= 80 ppm) and jitters (0.1 ms)
        assert abs(b.capture_time_s - idx / RATE) < 0.0052
        idx += b.samples.shape[0]
    # 64 samples per 2 ms physics step.
    assert idx == 64 * len(feats)
    audio = np.concatenate([b.samples for b in blocks])
    quiet = audio[: RATE // 4].astype(float)
    assert abs(quiet.mean() - 2061) < 3  # the ADC bias
    assert 1.5 < quiet.std() < 25  # sensor noise, ambient and mains of a few counts


def test_contact_raises_the_audio_band_energy_far_above_free_motion(spatula):
    feats, blocks = _record(spatula, 4)
    volts = decode_counts(np.concatenate([b.samples for b in blocks]))
    step = 64
    force, slip, jspeed = feats.T
    sliding = np.nonzero((force > 2.0) & (slip > 0.02))[0]
    free = np.nonzero((force == 0.0) & (jspeed > 0.05))[0]
    assert len(sliding) > 200 and len(free) > 200

    def energy(steps):
        # Runs of 0.1 s from the middle of each set.
        s = steps[len(steps) // 2 : len(steps) // 2 + 50]
        return band_energy(
            np.concatenate([volts[i * step : (i + 1) * step] for i in s]), RATE, (1000, 8000)
        )

    assert energy(sliding) > 100 * energy(free)


def test_channels_have_their_own_gains_and_delays(spatula):
    _, blocks = _record(spatula, 5)
    volts = decode_counts(np.concatenate([b.samples for b in blocks]))
    model = spatula.sim.audio_model  # this episode's gains (delays are the mounting's)
    assert model.channel_delays == AudioModel().channel_delays
    assert model.channel_gains != AudioModel().channel_gains
    # the loudest contact sample (knocks arrive with their own delays)
    knocks = (np.array(spatula.sim.synth.knock_times_s) * RATE).astype(int)
    mask = np.ones(len(volts), bool)
    for k in knocks[knocks < len(volts)]:
        mask[max(0, k - 9000) : k + 9000] = False
    loud = int(np.argmax(np.where(mask, np.abs(volts[:, 0]), 0.0)))
    seg = volts[max(0, loud - 8000) : loud + 8000]
    for c in range(1, 4):
        xc = np.correlate(seg[:, c] - seg[:, c].mean(), seg[:, 0] - seg[:, 0].mean(), "full")
        lag = int(np.argmax(xc)) - (len(seg) - 1)
        assert lag == model.channel_delays[c]
    rms = seg.std(axis=0)
    lowest = int(np.argmin(model.channel_gains))
    assert rms[lowest] < max(rms)  # the channel with the lowest contact gain is not the loudest


def test_camera_frames_are_jpeg_at_30_hz_with_the_render_size():
    from PIL import Image

    task = SpoonTask(render_size=(60, 80))
    try:
        task.reset(0, "test")
        task.clock.sleep_until(1.0)
        frames = task.sensors.poll().frames
    finally:
        task.close()
    assert len(frames) == 31  # t = 0, 1/30, ..., 1.0
    assert [f.index for f in frames] == list(range(31))
    assert frames[0].capture_time_s == 0.0
    times = np.array([f.capture_time_s for f in frames])
    np.testing.assert_allclose(np.diff(times), 1 / 30, atol=2.1e-3)
    img = Image.open(io.BytesIO(frames[-1].jpeg))
    assert img.format == "JPEG" and img.size == (80, 60)


def test_q_nominal_is_reachable_start(spoon):
    spoon.reset(0)
    assert FR3.within_limits(spoon.arm.state().q)
    assert Q_NOMINAL.shape == (7,)


def test_ht_sim_demos_writes_valid_episodes(tmp_path):
    from ht_service.cli import main
    from ht_service.episodes import EpisodeReader, validate_folder

    out = tmp_path / "demos"
    rc = main(
        [
            "sim",
            "demos",
            "--task",
            "spoon",
            "-n",
            "2",
            "--out",
            str(out),
            "--render",
            "48x64",
            "--seed",
            "3",
        ]
    )
    assert rc == 0
    summaries = validate_folder(out)
    assert len(summaries) == 2 and all(s.ok for s in summaries), summaries
    r = EpisodeReader(sorted(out.glob("*.h5"))[0])
    assert r.meta["task"] == "spoon" and r.meta["setting"] == "train" and r.meta["success"] is True
    assert r.meta["audio_dtype"] == "uint16" and r.meta["audio_channels"] == 4
    assert r.frame(0).shape == (48, 64, 3)
    n = len(r.step_times_s)
    assert abs(r.n_frames - n) <= 2
    assert r.audio.shape[0] == pytest.approx(n / 30 * RATE, rel=0.02)
    # The recorded actions replay to the recorded poses' motion (within the servo lag).
    assert np.abs(r.actions[:, :3]).max() <= 0.01 + 1e-9


def test_realtime_clock_follows_the_wall_clock_and_steps_the_physics():
    import time

    from client.sim.arm import SimClock

    task = SpoonTask(render_size=None, realtime=True)
    try:
        task.reset(0)
        clock = task.clock
        assert isinstance(clock, SimClock) and clock.realtime
        t0 = time.monotonic()
        start = clock.now()
        clock.sleep_until(start + 0.2)
        assert time.monotonic() - t0 >= 0.19
        assert task.sim.time == pytest.approx(start + 0.2, abs=0.002)
        time.sleep(0.1)
        blocks = task.sensors.poll().audio  # poll catches the physics up to the wall clock
        assert task.sim.time >= start + 0.29
        assert sum(b.samples.shape[0] for b in blocks) >= int(0.29 * RATE)
    finally:
        task.close()


def test_hidden_overrides_reject_unknown_keys():
    """(The camera's view of the hidden geometry is tested at full resolution, jointly over
    all occluded parameters, in tests/test_sim_visibility.py.)"""
    with pytest.raises(ValueError, match="unknown keys"):
        make_task("spatula", render_size=None).reset(0, hidden={"nope": 1.0})


def test_the_policy_frontend_hears_the_contact(spatula):
    """Through the real frontend (decoding the uint16 ADC codes with its bias and scale), the
    spectrogram frames during sliding contact are much louder than during free motion."""
    frontend = pytest.importorskip("ht_service.frontend")
    feats, blocks = _record(spatula, 6)
    audio = np.concatenate([b.samples for b in blocks])
    force, slip, jspeed = feats.T
    sliding = np.nonzero((force > 2.0) & (slip > 0.02))[0]
    free = np.nonzero((force == 0.0) & (jspeed > 0.05))[0]
    # Window ends (capture-rate samples) well inside each phase.
    ends = [int(sliding[len(sliding) // 2]) * 64, int(free[len(free) // 2]) * 64]
    cfg = frontend.FrontendConfig.preset("paper16k")
    spec = frontend.spectrogram_batch(audio, RATE, cfg, ends)
    tail = spec[:, 0, -20:, :].mean(axis=(1, 2))  # the last ~0.2 s of each window
    assert tail[0] - tail[1] > 10.0, tail


def test_recorded_actions_are_what_the_safety_layer_executed(tmp_path, monkeypatch):
    """An expert request the safety layer clamps is recorded as the delta the arm was commanded
    (the safety step's target.delta_ee), not the request, as client.runner.run_teleop does."""
    import client.sim.expert as expert_mod
    import client.sim.runner as runner_mod
    from ht_service.episodes import EpisodeReader

    requested: list[np.ndarray] = []
    executed: list[np.ndarray | None] = []
    real_make, real_safety = expert_mod.make_expert, runner_mod.make_safety

    def greedy_expert(task, height_error_m=0.0):
        ex = real_make(task, height_error_m)
        act = ex.act

        def act_big() -> np.ndarray:
            a = np.asarray(act(), dtype=np.float64) * 10.0  # beyond the 1 cm per-step clamp
            requested.append(a)
            return a

        ex.act = act_big
        return ex

    def watched_safety(task, config=None):
        safety = real_safety(task, config)
        step = safety.step

        def step_and_log(delta, now_s=None):
            out = step(delta, now_s)
            executed.append(None if out.target is None else np.array(out.target.delta_ee))
            return out

        safety.step = step_and_log
        return safety

    monkeypatch.setattr(expert_mod, "make_expert", greedy_expert)
    monkeypatch.setattr(runner_mod, "make_safety", watched_safety)
    # spatula: with the spoon's and the zipper's contacts the 10x steps reach the contact limit
    task = make_task("spatula", render_size=(48, 64))
    try:
        r = run_expert_episode(task, 5, out_path=tmp_path / "ep.h5", tail_s=0.1)
    finally:
        task.close()
    rec = EpisodeReader(r.path)
    got = np.asarray(rec.actions, dtype=np.float64)
    assert len(requested) == len(executed) == got.shape[0] == r.steps
    assert all(e is not None for e in executed)  # nothing refused in this episode
    np.testing.assert_allclose(got, np.stack(executed), atol=1e-7)  # float32 in the file
    req = np.stack(requested)
    clamped = np.linalg.norm(req[:, :3], axis=1) > 0.01 + 1e-9
    assert clamped.sum() >= 5  # the test exercises the clamp
    assert np.abs(got[clamped] - req[clamped]).max() > 1e-3
    assert np.linalg.norm(got[:, :3], axis=1).max() <= 0.01 + 1e-6  # the arm's motion limit
