"""Episode files: round trip, crash safety, damaged-file validation, geometry, synthetic data."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from ht_service import geometry
from ht_service.episodes import (
    DEFAULT_ADC_BIAS,
    EPISODE_SCHEMA_VERSION,
    EpisodeError,
    EpisodeReader,
    EpisodeWriter,
    gap_fill_value,
    validate_folder,
)
from ht_service.imaging import ImageSpec, decode_jpeg, encode_jpeg, preprocess
from ht_service.synthetic import SyntheticSpec, write_synthetic_dataset, write_synthetic_episode


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = geometry.euler_to_matrix(np.array([0.1, -0.2, yaw]))
    t[:3, 3] = (x, 0.1, 0.3)
    return t


def _write_small(path: Path, n_steps: int = 5, actions: bool = True, **kw) -> Path:
    rng = np.random.default_rng(1)
    with EpisodeWriter(
        path,
        task="t",
        setting="s1",
        audio_rate_hz=32000,
        audio_channels=4,
        audio_dtype="int16",
        mic_latency_s=0.012,
        metadata={"operator": "x"},
        **kw,
    ) as w:
        for b in range(4):
            block = rng.integers(-1000, 1000, size=(100, 4)).astype(np.int16)
            w.add_audio(block, 10 + 100 * b, 5.0 + (100 * b) / 32000)
        for i in range(n_steps):
            rgb = np.full((24, 32, 3), 10 * i, dtype=np.uint8)
            w.add_frame(encode_jpeg(rgb), 5.0 + i / 30)
            w.add_step(
                5.0 + i / 30,
                _pose(0.01 * i, 0.02 * i),
                np.arange(6, dtype=float) * i if actions else None,
                q=np.full(7, 0.1 * i),
            )
        return w.finish(success=True, reward=2.5)


def test_round_trip(tmp_path: Path) -> None:
    p = _write_small(tmp_path / "a.h5")
    assert p == tmp_path / "a.h5" and p.exists()
    assert not (tmp_path / "a.h5.partial").exists()
    with EpisodeReader(p) as r:
        m = r.meta
        assert m["schema_version"] == EPISODE_SCHEMA_VERSION
        assert (m["task"], m["setting"], m["success"], m["reward"]) == ("t", "s1", True, 2.5)
        assert m["mic_latency_s"] == pytest.approx(0.012)
        assert m["metadata"] == {"operator": "x"}
        assert r.audio.shape == (400, 4) and r.audio.dtype == np.int16
        np.testing.assert_array_equal(r.audio_sample_index, [10, 110, 210, 310])
        assert r.n_frames == 5 and r.frame(3)[0, 0, 0] == pytest.approx(30, abs=3)
        assert r.jpeg(0)[:2] == b"\xff\xd8"
        assert r.ee_poses.shape == (5, 4, 4) and r.q.shape == (5, 7)
        np.testing.assert_allclose(r.actions[4], np.arange(6) * 4)
        assert r.sample_at_time(5.0 + 200 / 32000) == 200
        assert r.frame_index_at(5.0 + 2.5 / 30) == 2
        r.verify(decode_frames="all")


def test_actions_derived_from_poses(tmp_path: Path) -> None:
    p = _write_small(tmp_path / "b.h5", actions=False)
    with EpisodeReader(p) as r:
        assert not r.actions_recorded.any()
        for t in range(4):
            np.testing.assert_allclose(
                geometry.apply_delta(r.ee_poses[t], r.actions[t]), r.ee_poses[t + 1], atol=1e-12
            )
        np.testing.assert_array_equal(r.actions[-1], 0.0)


def test_writer_errors_and_abort(tmp_path: Path) -> None:
    kw = dict(task="t", setting="s", audio_rate_hz=32000, audio_channels=4, audio_dtype="int16")
    with pytest.raises(ValueError, match="audio_dtype"):
        EpisodeWriter(tmp_path / "x.h5", **{**kw, "audio_dtype": "int8"})
    with pytest.raises(ValueError, match=r"\.h5"):
        EpisodeWriter(tmp_path / "x.hdf", **kw)
    w = EpisodeWriter(tmp_path / "x.h5", **kw)
    with pytest.raises(ValueError, match="shape"):
        w.add_audio(np.zeros((10, 3), np.int16), 0, 0.0)
    with pytest.raises(ValueError, match="dtype"):
        w.add_audio(np.zeros((10, 4), np.float32), 0, 0.0)
    w.add_audio(np.zeros((10, 4), np.int16), 0, 0.0)
    with pytest.raises(ValueError, match="overlaps"):
        w.add_audio(np.zeros((10, 4), np.int16), 5, 0.0)
    with pytest.raises(ValueError, match="ee_pose"):
        w.add_step(0.0, np.eye(3))
    with pytest.raises(ValueError, match="non-empty bytes, got 0 bytes"):
        w.add_frame(b"", 0.0)
    w.add_step(0.0, np.eye(4), q=np.zeros(7))
    with pytest.raises(ValueError, match="step 1 has no q"):
        w.add_step(0.1, np.eye(4))
    assert (tmp_path / "x.h5.partial").exists()
    w.abort()
    assert not (tmp_path / "x.h5.partial").exists() and not (tmp_path / "x.h5").exists()
    # an exception inside the context manager aborts
    with pytest.raises(RuntimeError), EpisodeWriter(tmp_path / "y.h5", **kw) as w2:
        w2.add_step(0.0, np.eye(4))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    _write_small(tmp_path / "z.h5")
    with pytest.raises(FileExistsError):
        EpisodeWriter(tmp_path / "z.h5", **kw)


def test_audio_gap_is_filled_and_recorded(tmp_path: Path) -> None:
    # A gap holds the value that decodes to 0.0 (the streaming frontend's zero fill), not the
    # last sample: the last sample here is 3000, far from the episode's ADC bias of 2000.
    kw = dict(task="t", setting="s", audio_rate_hz=1000, audio_channels=1, audio_dtype="uint16")
    with EpisodeWriter(tmp_path / "g.h5", metadata={"adc_bias": 2000}, **kw) as w:
        w.add_audio(np.full((10, 1), 3000, np.uint16), 0, 0.0)
        w.add_audio(np.full((10, 1), 3100, np.uint16), 15, 0.015)
        w.add_step(0.0, np.eye(4))
    with EpisodeReader(tmp_path / "g.h5") as r:
        assert r.audio.shape == (25, 1)
        np.testing.assert_array_equal(r.audio[10:15, 0], 2000)  # decoded zero, not held 3000
        np.testing.assert_array_equal(r.audio[:10, 0], 3000)  # recorded samples untouched
        np.testing.assert_array_equal(r.audio[15:, 0], 3100)
        np.testing.assert_array_equal(r.audio_gaps, [[10, 5]])
        assert r.meta["gap_samples"] == 5 and r.sample_at_time(0.015) == 15
    kw16 = dict(kw, audio_dtype="int16", audio_channels=2)
    with EpisodeWriter(tmp_path / "i.h5", **kw16) as w:
        w.add_audio(np.full((4, 2), 700, np.int16), 100, 0.0)
        w.add_audio(np.full((4, 2), -5, np.int16), 107, 0.007)
        w.add_step(0.0, np.eye(4))
    with EpisodeReader(tmp_path / "i.h5") as r:
        np.testing.assert_array_equal(r.audio[4:7], 0)
        np.testing.assert_array_equal(r.audio_gaps, [[4, 3]])


def test_gap_fill_value_and_old_files_with_held_gaps(tmp_path: Path) -> None:
    assert gap_fill_value("int16") == 0 and gap_fill_value("float32") == 0
    assert gap_fill_value("uint16") == round(DEFAULT_ADC_BIAS)
    assert gap_fill_value("uint16", 2047.6) == 2048
    with pytest.raises(ValueError, match=r"adc_bias.*70000"):
        gap_fill_value("uint16", 70000)
    with pytest.raises(ValueError, match=r"audio_dtype.*'int8'"):
        gap_fill_value("int8")
    kw = dict(task="t", setting="s", audio_rate_hz=1000, audio_channels=1, audio_dtype="uint16")
    with pytest.raises(ValueError, match=r"adc_bias.*'high'"):
        EpisodeWriter(tmp_path / "bad.h5", metadata={"adc_bias": "high"}, **kw)
    path = tmp_path / "old.h5"
    with EpisodeWriter(path, **kw) as w:
        w.add_audio(np.full((10, 1), 3000, np.uint16), 0, 0.0)
        w.add_audio(np.full((10, 1), 3100, np.uint16), 15, 0.015)
        w.add_step(0.0, np.eye(4))
    import h5py

    with h5py.File(path, "r+") as f:  # what the schema-1 writer used to store: the held sample
        f["audio/samples"][10:15] = 3000
    with EpisodeReader(path) as r:
        np.testing.assert_array_equal(r.audio[10:15, 0], 3000)  # the file is read as stored

        class Cfg:
            adc_bias, adc_scale = 2061.0, 2400.0

        fixed = r.audio_for_frontend(Cfg())
        np.testing.assert_array_equal(fixed[10:15, 0], 2061)
        np.testing.assert_array_equal(fixed[:10, 0], 3000)
        assert fixed.dtype == np.uint16 and r.audio[12, 0] == 3000  # a copy
        Cfg.adc_bias = 2061.5  # not representable in uint16: decoded float32, gaps exactly 0
        f32 = r.audio_for_frontend(Cfg())
        assert f32.dtype == np.float32
        np.testing.assert_array_equal(f32[10:15, 0], 0.0)
        assert f32[0, 0] == np.float32((3000 - 2061.5) * np.float32(1 / np.float32(2400)))
        with pytest.raises(ValueError, match=r"fill_value 1\.5"):
            r.audio_gap_filled(1.5)


def test_default_adc_calibration_is_the_frontends() -> None:
    fe = pytest.importorskip("ht_service.frontend")
    from ht_service.episodes import DEFAULT_ADC_SCALE

    cfg = fe.FrontendConfig()
    assert (cfg.adc_bias, cfg.adc_scale) == (DEFAULT_ADC_BIAS, DEFAULT_ADC_SCALE)
    # the fill value decodes to exactly 0.0 through the frontend's own decoding
    fill = np.full((4000, 2), gap_fill_value("uint16", cfg.adc_bias), np.uint16)
    spec = fe.spectrogram(fill, 16000, cfg.without_normalization())
    zeros = fe.spectrogram(np.zeros((4000, 2), np.float32), 16000, cfg.without_normalization())
    np.testing.assert_array_equal(spec, zeros)


_KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from ht_service.episodes import EpisodeWriter
    w = EpisodeWriter(sys.argv[1], task="t", setting="s", audio_rate_hz=32000,
                      audio_channels=4, audio_dtype="int16")
    i = 0
    while True:
        w.add_audio(np.zeros((1000, 4), np.int16), 1000 * i, i / 32.0)
        w.add_step(i / 30, np.eye(4))
        if i == 3:
            w.flush()
            print("recording", flush=True)
        i += 1
        time.sleep(0.005)
    """
)


def test_killed_writer_leaves_earlier_episodes_intact(tmp_path: Path) -> None:
    good = _write_small(tmp_path / "ep_0000.h5")
    before = good.read_bytes()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER, str(tmp_path / "ep_0001.h5")],
        stdout=subprocess.PIPE,
        env=env,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == b"recording"
        time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=20)
    assert not (tmp_path / "ep_0001.h5").exists()
    assert (tmp_path / "ep_0001.h5.partial").exists()
    assert good.read_bytes() == before
    results = {Path(r.path).name: r for r in validate_folder(tmp_path)}
    assert results["ep_0000.h5"].ok
    assert not results["ep_0001.h5.partial"].ok
    assert "unfinished" in results["ep_0001.h5.partial"].error


def test_validate_reports_damaged_files_and_keeps_others(tmp_path: Path) -> None:
    for i in range(3):
        _write_small(tmp_path / f"ep_{i}.h5", n_steps=5 + i)
    # truncated: cut the file in half
    data = (tmp_path / "ep_1.h5").read_bytes()
    (tmp_path / "ep_1.h5").write_bytes(data[: len(data) // 2])
    # inconsistent: a count attribute that disagrees with the data
    import h5py

    with h5py.File(tmp_path / "ep_2.h5", "r+") as f:
        f.attrs["n_frames"] = 99
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    res = {Path(r.path).name: r for r in validate_folder(tmp_path)}
    assert res["ep_0.h5"].ok and res["ep_0.h5"].n_steps == 5
    assert not res["ep_1.h5"].ok and "ep_1.h5" in res["ep_1.h5"].error
    assert not res["ep_2.h5"].ok and "n_frames says 99" in res["ep_2.h5"].error
    assert not res["junk.h5"].ok
    with pytest.raises(EpisodeError):
        EpisodeReader(tmp_path / "junk.h5")


def test_cli_validate_and_summary(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from ht_service.cli import main

    _write_small(tmp_path / "ep_0.h5")
    assert main(["episodes", "validate", str(tmp_path)]) == 0
    assert "1 ok, 0 bad" in capsys.readouterr().out
    assert main(["episodes", "summary", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["usable"] == 1 and summary["settings"] == {"s1": 1}
    (tmp_path / "ep_1.h5").write_bytes(b"\x89HDF\r\n")
    assert main(["episodes", "validate", str(tmp_path)]) == 1


def test_cli_synth(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from ht_service.cli import main

    argv = ["episodes", "synth", str(tmp_path), "--n", "3", "--steps", "12",
            "--settings", "train_a,test_a", "--audio-dtype", "uint16"]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    assert main(["episodes", "summary", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["usable"] == 3 and summary["steps"] == 36
    assert summary["settings"] == {"train_a": 2, "test_a": 1}
    assert summary["audio"] == ["4 ch uint16 @ 32000 Hz"]


def test_geometry_conventions() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = _pose(rng.normal(), rng.normal())
        d = np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.3, 3)])
        b = geometry.apply_delta(a, d)
        np.testing.assert_allclose(geometry.pose_delta(a, b), d, atol=1e-10)
    # extrinsic XYZ, base frame: a pure yaw delta rotates the base x axis into base y
    d = np.array([0, 0, 0, 0, 0, np.pi / 2])
    out = geometry.apply_delta(np.eye(4), d)
    np.testing.assert_allclose(out[:3, 0], [0, 1, 0], atol=1e-12)
    # the delta is applied on the left (base frame), not in the tool frame
    start = np.eye(4)
    start[:3, :3] = geometry.euler_to_matrix(np.array([np.pi / 2, 0, 0]))
    out = geometry.apply_delta(start, d)
    np.testing.assert_allclose(
        out[:3, :3], geometry.euler_to_matrix(np.array([0, 0, np.pi / 2])) @ start[:3, :3]
    )
    with pytest.raises(ValueError, match="delta"):
        geometry.apply_delta(np.eye(4), np.zeros(5))


def test_imaging() -> None:
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[:, 320:] = 200
    spec = ImageSpec(256, 224)
    assert ImageSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    x = preprocess(decode_jpeg(encode_jpeg(rgb, quality=95)), spec)
    assert x.shape == (3, 224, 224) and x.dtype == np.float32
    assert x.max() > 150 and x[:, :, :100].max() < 20  # left half dark, 0..255 range
    with pytest.raises(ValueError, match="crop"):
        ImageSpec(64, 72)
    with pytest.raises(ValueError, match="not a decodable"):
        decode_jpeg(b"garbage")


def test_synthetic_depends_on_image_and_audio(tmp_path: Path) -> None:
    paths = write_synthetic_dataset(tmp_path, 4, seed=3, n_steps=40)
    assert [p.name for p in paths] == ["ep_0000.h5", "ep_0001.h5", "ep_0002.h5", "ep_0003.h5"]
    assert all(r.ok for r in validate_folder(tmp_path, decode_frames="all"))
    sides = []
    for p in paths:
        with EpisodeReader(p) as r:
            md = r.meta["metadata"]
            c = md["contact_step"]
            sides.append(md["marker_side"])
            assert 0 < c < 40
            assert np.all(r.actions[:c, 2] < 0) and np.all(r.actions[c:, 2] == 0)
            assert np.all(np.sign(r.actions[c:, 0]) == md["marker_side"])
            mono = r.audio.astype(np.float64).mean(axis=1)
            contact_row = r.sample_at_time(r.step_times_s[c])
            quiet = mono[: contact_row - 2000].std()
            loud = mono[contact_row:].std()
            assert loud > 10 * quiet  # contact is loud, before contact is quiet
            # the marker side is visible: the red square is on that side of the image
            img = r.frame(0).astype(int)
            red = (img[..., 0] > 150) & (img[..., 1] < 80)
            col = np.nonzero(red)[1].mean()
            assert np.sign(col - img.shape[1] / 2) == md["marker_side"]
    assert sorted(set(sides)) == [-1, 1]
    # uint16 with ADC bias also works, and derived actions match recorded ones
    p = write_synthetic_episode(
        tmp_path / "u.h5", seed=1, spec=SyntheticSpec(n_steps=20, audio_dtype="uint16")
    )
    q = write_synthetic_episode(
        tmp_path / "v.h5", seed=1, spec=SyntheticSpec(n_steps=20), record_actions=False
    )
    with EpisodeReader(p) as r, EpisodeReader(q) as s:
        assert r.audio.dtype == np.uint16 and abs(np.median(r.audio) - 2061) < 20
        np.testing.assert_allclose(s.actions[:-1], r.actions[:-1], atol=1e-9)


def test_light_modules_do_not_import_torch() -> None:
    code = (
        "import sys, ht_service.episodes, ht_service.synthetic, ht_service.geometry, "
        "ht_service.imaging, ht_service.episodes_cli, ht_service.policy.cli, "
        "ht_service.policy.config, ht_service.policy.normalization; "
        "from ht_service.policy import ModelConfig; "
        "print('torch' in sys.modules)"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
