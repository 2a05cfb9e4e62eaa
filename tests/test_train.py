"""Dataset samples, behaviour-cloning training, resume, variants, BYOL-A and t-SNE (tiny config)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
frontend = pytest.importorskip("ht_service.frontend")

from ht_service.episodes import EpisodeReader  # noqa: E402
from ht_service.imaging import ImageSpec  # noqa: E402
from ht_service.policy.config import VARIANTS, ByolConfig, ModelConfig, TrainConfig  # noqa: E402
from ht_service.policy.dataset import (  # noqa: E402
    StepDataset,
    apply_audio_normalization,
    compute_normalization,
    frame_indices_for_steps,
    load_episode_data,
    make_frontend_config,
    split_episodes,
)
from ht_service.policy.run import load_run  # noqa: E402
from ht_service.policy.train import train  # noqa: E402
from ht_service.synthetic import write_synthetic_dataset  # noqa: E402

torch.set_num_threads(1)

# tiny, fast, deterministic: no augmentation unless a test asks for it
TCFG = TrainConfig.tiny(epochs=1, batch_size=32, aug_p=0.0, num_threads=1)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("episodes")
    write_synthetic_dataset(d, 4, seed=5, n_steps=40, mic_latency_s=0.05)
    return d


@pytest.fixture(scope="module")
def avid_encoders(episodes: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An in-domain AVID audio encoder from a one-epoch tiny `ht pretrain avid` run: the
    `avid` and `frozen_audio` variants train only from pretrained audio weights."""
    from ht_service.policy.avid import pretrain_avid
    from ht_service.policy.config import AvidConfig

    out = tmp_path_factory.mktemp("avid")
    cfg = AvidConfig.tiny(epochs=1, clip_stride=4, batch_size=16, retrieval_n=8, num_threads=1)
    pretrain_avid(episodes, out, cfg, progress=False)
    return out / "encoders.safetensors"


def test_frame_offsets_repeat_the_first_frame() -> None:
    ft = np.arange(100) / 30.0
    cur, idx = frame_indices_for_steps(ft, ft + 0.001, (-45, -30, -15, 0), 30.0)
    np.testing.assert_array_equal(cur, np.arange(100))
    np.testing.assert_array_equal(idx[60], [15, 30, 45, 60])
    np.testing.assert_array_equal(idx[20], [0, 0, 5, 20])
    np.testing.assert_array_equal(idx[0], [0, 0, 0, 0])
    # a dropped frame: the nearest captured frame stands in
    ft2 = np.delete(ft, 30)
    _, idx2 = frame_indices_for_steps(ft2, ft2, (-30, 0), 30.0)
    assert ft2[idx2[59, 0]] == pytest.approx(ft[30], abs=1.01 / 30)


def test_samples_match_episode_timing(episodes: Path) -> None:
    cfg = ModelConfig.tiny()
    fcfg = make_frontend_config(cfg, {"adc_bias": 2061, "adc_scale": 2400})
    path = episodes / "ep_0000.h5"
    e = load_episode_data(path, cfg, fcfg)
    with EpisodeReader(path) as r:
        t = 25
        f = r.frame_index_at(r.step_times_s[t])
        assert e.frame_idx[t].tolist() == [0, 0, 10, 25]
        assert e.audio_end[t] == r.sample_at_time(r.frame_times_s[f] + 0.05)
        raw = frontend.spectrogram_batch(
            r.audio, 32000, fcfg.without_normalization(), [e.audio_end[t]]
        )
        np.testing.assert_allclose(e.raw_spec[t], raw[0], rtol=1e-6)
        actions = r.actions
    norm = compute_normalization([e], TCFG, fcfg)
    np.testing.assert_allclose(norm.action_mean, actions.mean(axis=0))
    assert norm.audio_mean.shape == (fcfg.n_bins,)
    apply_audio_normalization([e], norm, fcfg)
    ds = StepDataset([e], cfg, norm, TCFG)
    b = ds.batch(np.array([t, 39]))
    assert b["images"].shape == (2, 4, 3, 64, 64) and b["images"].max() > 100
    np.testing.assert_allclose(b["target"][0].numpy(), norm.normalize_actions(actions[25:33]), 1e-5)
    np.testing.assert_array_equal(b["mask"][1].numpy(), [1, 0, 0, 0, 0, 0, 0, 0])
    # the normalised features are what the frontend produces with the saved normalisation
    ref = frontend.spectrogram_batch(
        EpisodeReader(path).audio, 32000, frontend.FrontendConfig.from_dict(norm.frontend),
        [e.audio_end[t]],
    )  # fmt: skip
    np.testing.assert_allclose(b["spec"][0].numpy(), ref[0], rtol=1e-4, atol=1e-4)
    assert split_episodes(["a", "b", "c", "d", "e"], 0.2, 0) == split_episodes(
        ["e", "d", "c", "b", "a"], 0.2, 0
    )


def _fit(episodes: Path, run: Path, variant: str) -> tuple[list[dict], np.ndarray, float]:
    """Train the tiny model 20 epochs; return metrics, first-action errors (robot units) on the
    training episodes and the share of steps whose phase (descend vs slide) is right."""
    cfg = ModelConfig.tiny(variant, dropout=0.0)
    tcfg = TrainConfig.tiny(epochs=20, patience=50, batch_size=16, lr=3e-3, val_fraction=0.25,
                            aug_p=0.0, num_threads=1)  # fmt: skip
    rec = train(episodes, run, cfg, tcfg, progress=False)
    assert rec["stopped"] == "epochs"
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    net, cfg2, norm = load_run(run)
    assert cfg2 == cfg
    split = json.loads((run / "config.json").read_text())["split"]
    fcfg = None
    if cfg.has_audio:
        fcfg = frontend.FrontendConfig.from_dict(norm.frontend).without_normalization()
    data = [load_episode_data(episodes / n, cfg, fcfg) for n in split["train"]]
    apply_audio_normalization(data, norm, fcfg)
    ds = StepDataset(data, cfg, norm, tcfg)
    b = ds.batch(np.arange(len(ds)))
    with torch.no_grad():
        pred = norm.denormalize_actions(net(b["images"], b["spec"])[:, 0].numpy())
    truth = np.concatenate([d.actions for d in data])
    phase = float(np.mean((pred[:, 2] < -0.0025) == (truth[:, 2] < -0.0025)))
    return rows, np.abs(pred - truth), phase


def test_loss_falls_and_tiny_model_fits_with_audio(episodes: Path, tmp_path: Path) -> None:
    # the paper's network with a random audio encoder (`avid` needs pretrained audio weights)
    rows, err, phase = _fit(episodes, tmp_path / "av", "scratch")
    assert len(rows) == 20
    # (H-step chunks reaching past an unpredictable contact time keep a loss floor; the first
    # action is what must fit closely)
    assert rows[-1]["train_loss"] < 0.2 * rows[0]["train_loss"]
    assert (tmp_path / "av" / "loss.png").stat().st_size > 1000
    assert err[:, :3].mean() < 0.001  # metres; actions are 5 mm steps
    assert phase > 0.9  # descend vs slide is right almost everywhere
    # without audio the phase cannot be known (the camera does not see the contact)
    vo_rows, _, vo_phase = _fit(episodes, tmp_path / "vo", "vision_only")
    assert vo_phase < phase - 0.15
    # on held-out episodes too: the best validation loss (the checkpoint training keeps) of the
    # vision-only model stays well above the audio-visual one's
    best = min(r["val_loss"] for r in rows)
    vo_best = min(r["val_loss"] for r in vo_rows)
    assert vo_best > 2 * best


@pytest.mark.parametrize("variant", VARIANTS)
def test_each_variant_trains_one_epoch(
    variant: str, episodes: Path, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    needs_avid = variant in ("avid", "frozen_audio")
    enc = request.getfixturevalue("avid_encoders") if needs_avid else None
    rec = train(
        episodes, tmp_path / variant, ModelConfig.tiny(variant), TCFG, encoders=enc,
        progress=False,
    )  # fmt: skip
    assert rec["variant"] == variant and rec["epochs_completed"] == 1
    audio = rec["weights"]["audio"]
    if variant == "vision_only":
        assert audio is None
    else:
        assert audio["origin"] == ("avid_in_domain" if needs_avid else "random")
    assert np.isfinite(rec["final_train_loss"]) and np.isfinite(rec["best_val_loss"])
    net, cfg, norm = load_run(tmp_path / variant)
    assert cfg.variant == variant and (net.audio_encoder is None) == (variant == "vision_only")
    saved = json.loads((tmp_path / variant / "normalization.json").read_text())
    assert (saved["audio_mean"] is None) == (variant == "vision_only")
    np.testing.assert_allclose(saved["action_std"], norm.action_std)


def test_step_stride_samples_every_nth_step_with_full_targets(
    episodes: Path, tmp_path: Path
) -> None:
    cfg = ModelConfig.tiny("vision_only")
    data = [load_episode_data(episodes / f"ep_000{i}.h5", cfg, None) for i in range(2)]
    n_steps = [e.n_steps for e in data]
    assert n_steps == [40, 40]  # not a multiple of 3: the last sample is step 39
    norm = compute_normalization(data, TCFG, None)
    full = StepDataset(data, cfg, norm, TCFG)
    strided = StepDataset(data, cfg, norm, TrainConfig.tiny(step_stride=3, aug_p=0.0))
    assert len(full) == 80 and len(strided) == 2 * 14  # ceil(40 / 3) per episode
    want = [(ei, t) for ei in range(2) for t in range(0, 40, 3)]
    assert strided.index.tolist() == [list(p) for p in want]
    assert strided.index[13].tolist() == [0, 39] and strided.index[14].tolist() == [1, 0]
    # the H-step targets (and their masks past the end) are those of the same steps at stride 1
    b = strided.batch(np.arange(len(strided)))
    rows = np.array([ei * 40 + t for ei, t in want])
    ref = full.batch(rows)
    np.testing.assert_array_equal(b["target"].numpy(), ref["target"].numpy())
    np.testing.assert_array_equal(b["mask"].numpy(), ref["mask"].numpy())
    np.testing.assert_array_equal(b["images"].numpy(), ref["images"].numpy())
    assert b["mask"][13].tolist() == [1, 0, 0, 0, 0, 0, 0, 0]  # step 39 of 40
    # step 3's target runs over steps 3..10 (steps 4, 5 are not samples but are targets)
    np.testing.assert_allclose(
        b["target"][1].numpy(), norm.normalize_actions(data[0].actions[3:11]), rtol=1e-6
    )
    # training at stride 3: a third of the samples (train and validation), and the action
    # statistics still come from every training step
    tcfg = TrainConfig.tiny(epochs=1, batch_size=8, aug_p=0.0, num_threads=1, step_stride=3)
    rec = train(episodes, tmp_path / "s3", cfg, tcfg, progress=False)
    assert rec["epochs_completed"] == 1 and np.isfinite(rec["best_val_loss"])
    assert (rec["step_stride"], rec["n_train_samples"], rec["n_val_samples"]) == (3, 3 * 14, 14)
    assert rec["n_train_steps"] == 3 * 40
    split = json.loads((tmp_path / "s3" / "config.json").read_text())
    assert split["train"]["step_stride"] == 3
    saved = json.loads((tmp_path / "s3" / "normalization.json").read_text())
    all_steps = np.concatenate(
        [load_episode_data(episodes / n, cfg, None).actions for n in split["split"]["train"]]
    )
    np.testing.assert_allclose(saved["action_mean"], all_steps.mean(axis=0), rtol=1e-9)
    _, _, norm2 = load_run(tmp_path / "s3")
    floor = np.asarray(tcfg.action_std_floor)
    np.testing.assert_allclose(norm2.action_std, np.maximum(all_steps.std(axis=0), floor))
    sampled = np.concatenate(
        [load_episode_data(episodes / n, cfg, None).actions[::3] for n in split["split"]["train"]]
    )
    assert np.abs(sampled.mean(axis=0) - all_steps.mean(axis=0)).max() > 1e-5  # it would show


def test_step_stride_config_and_cli(tmp_path: Path) -> None:
    from ht_service.cli import build_parser
    from ht_service.evidence.pipeline import trainer_supports

    assert TrainConfig.paper().step_stride == 1  # every step: the paper recipe
    tcfg = TrainConfig.tiny(step_stride=4)
    back = TrainConfig.from_dict(json.loads(json.dumps(tcfg.to_dict())))
    assert back == tcfg and back.step_stride == 4
    old = tcfg.to_dict()
    del old["step_stride"]  # a run folder written before the option: every step
    assert TrainConfig.from_dict(old).step_stride == 1
    for bad in (0, -2, 1.5, True, "3"):
        with pytest.raises(ValueError, match=f"TrainConfig.step_stride must be a positive int, "
                                             f"got {bad!r}".replace(".", r"\.")):  # fmt: skip
            TrainConfig.tiny(step_stride=bad)
    # the flag the evidence pipeline looks for and passes
    assert trainer_supports("--step-stride")
    args = build_parser().parse_args(
        ["train", "--episodes", "e", "--out", str(tmp_path), "--step-stride", "5"]
    )
    assert args.step_stride == 5


def test_resume_continues_where_it_stopped(episodes: Path, tmp_path: Path) -> None:
    tcfg = TrainConfig.tiny(epochs=3, batch_size=32, aug_p=0.5, num_threads=1)
    cfg = ModelConfig.tiny()
    train(episodes, tmp_path / "full", cfg, tcfg, progress=False)
    rec = train(episodes, tmp_path / "cut", cfg, tcfg, progress=False, stop_after_epochs=1)
    assert rec["stopped"] == "interrupted"
    assert len((tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()) == 1
    rec = train(episodes, tmp_path / "cut", resume=True, progress=False)
    assert rec["epochs_completed"] == 3
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0)
    la = [json.loads(x)["train_loss"] for x in (tmp_path / "full" / "metrics.jsonl").open()]
    lb = [json.loads(x)["train_loss"] for x in (tmp_path / "cut" / "metrics.jsonl").open()]
    assert la == lb and len(la) == 3


def test_byola_pretraining_feeds_the_byola_variant(episodes: Path, tmp_path: Path) -> None:
    from ht_service.policy.byola import pretrain_byola

    rec = pretrain_byola(episodes, tmp_path / "byola", ByolConfig.tiny(epochs=1), progress=False)
    assert rec["windows"] == 160 and np.isfinite(rec["final_loss"])
    sd = torch.load(tmp_path / "byola" / "byola.pt", weights_only=True)["state_dict"]
    run = train(
        episodes,
        tmp_path / "run",
        ModelConfig.tiny("byola"),
        TCFG,
        byola=tmp_path / "byola" / "byola.pt",
        progress=False,
    )
    assert run["pretrained"]["audio"] == "BYOL-A from byola.pt"
    assert sd["features.0.weight"].shape == (8, 1, 3, 3)


def test_byola_augmentations() -> None:
    from ht_service.policy.byola import ByolaAugment

    cfg = ByolConfig.tiny(mixup_memory=3, running_norm_epochs=1)
    aug = ByolaAugment(cfg, n_samples_per_epoch=4, generator=torch.Generator().manual_seed(0))
    xs = [torch.randn(1, 64, 200) * 2 + 5 for _ in range(6)]
    outs = [aug(x) for x in xs]
    assert all(o.shape == (1, 64, 200) and torch.isfinite(o).all() for o in outs)
    assert len(aug.memory) == 3  # FIFO memory is bounded
    assert aug.n_seen == 4  # running statistics froze after one epoch's worth of samples
    mean = aug.sum / aug.count
    assert mean == pytest.approx(5.0, abs=0.1)
    assert not torch.allclose(outs[1], aug.running_norm(xs[1]))  # mixed and cropped


def test_cli_train_and_tsne(episodes: Path, tmp_path: Path) -> None:
    import shutil

    from ht_service.cli import main
    from ht_service.policy.tsne import tsne_figure

    folder = tmp_path / "eps"
    shutil.copytree(episodes, folder)
    (folder / "ep_9999.h5").write_bytes(b"\x89HDF\r\n\x1a\n truncated")  # a damaged file
    run = tmp_path / "run"
    argv = ["train", "--episodes", str(folder), "--out", str(run), "--config", "tiny",
            "--epochs", "1", "--threads", "1", "--no-progress",
            "--max-train-episodes", "2"]  # fmt: skip
    assert main(argv) == 0
    record = json.loads((run / "training.json").read_text())
    assert len(record["skipped_episodes"]) == 1 and "ep_9999.h5" in record["skipped_episodes"][0]
    assert (record["n_train_episodes"], record["n_val_episodes"]) == (2, 1)  # 3 train -> 2
    for name in ("model.pt", "last.pt", "config.json", "normalization.json", "metrics.jsonl",
                 "training.json", "loss.png"):  # fmt: skip
        assert (run / name).exists(), name
    assert main(["policy", "tsne", "--run", str(run), "--episodes", str(episodes),
                 "--out", str(tmp_path / "tsne.png"), "--stride", "2"]) == 0  # fmt: skip
    assert (tmp_path / "tsne.png").stat().st_size > 1000
    a = tsne_figure(run, episodes, tmp_path / "a.png", step_stride=2)
    b = tsne_figure(run, episodes, tmp_path / "b.png", step_stride=2)
    assert a["points"] == 80 and a["settings"] == ["train_a", "train_b"]
    np.testing.assert_allclose(a["embedding"], b["embedding"])  # deterministic


def _gap_episode(path: Path, metadata: dict, control_rate_hz: float = 30.0) -> list[tuple]:
    """A uint16 episode whose device counter jumps twice (dropped input); returns the blocks."""
    from ht_service.episodes import EpisodeWriter
    from ht_service.imaging import encode_jpeg

    rng = np.random.default_rng(3)
    rate, first, t0 = 32000, 5000, 10.0
    blocks = []
    with EpisodeWriter(path, task="t", setting="s", audio_rate_hz=rate, audio_channels=4,
                       audio_dtype="uint16", control_rate_hz=control_rate_hz,
                       metadata=metadata) as w:  # fmt: skip
        idx = first
        for k in range(80):  # 80 x 1067 samples, about 2.7 s
            if k in (40, 55):
                idx += 3000 if k == 40 else 700  # dropped input
            x = rng.normal(0, 0.05, size=(1067, 4)) + (0.3 if k % 7 == 0 else 0.0)
            block = np.clip(np.round(2061 + 2400 * x), 0, 65535).astype(np.uint16)
            t = t0 + (idx - first) / rate
            w.add_audio(block, idx, t)
            blocks.append((block, idx, t))
            idx += 1067
        for i in range(80):
            w.add_frame(encode_jpeg(np.full((24, 32, 3), 3 * i, np.uint8)), t0 + i / 30)
            w.add_step(t0 + i / 30, np.eye(4))
    return blocks


@pytest.mark.parametrize("old_file", [False, True])
def test_training_audio_equals_streaming_with_gaps(tmp_path: Path, old_file: bool) -> None:
    """Training features of windows over dropped input equal the streaming server's: the gap is
    decoded zeros in both. ``old_file``: the gap holds the last sample (what the recorder used to
    write); the dataset still reads it as the streaming frontend's zeros."""
    path = tmp_path / "gap.h5"
    blocks = _gap_episode(path, {"adc_bias": 2061, "adc_scale": 2400})
    if old_file:
        import h5py

        with h5py.File(path, "r+") as f:
            for row, length in f["audio/gaps"][...]:
                f["audio/samples"][row : row + length] = f["audio/samples"][row - 1]
    cfg = ModelConfig.tiny()
    fcfg = make_frontend_config(cfg, {"adc_bias": 2061, "adc_scale": 2400})
    e = load_episode_data(path, cfg, fcfg)
    with EpisodeReader(path) as r:
        assert r.audio_gaps.shape == (2, 2)
        first = r.first_sample_counter
    # steps whose windows hold the first gap (rows 42680..45680) and end on real samples after it
    gap_end = 40 * 1067 + 3000
    steps = [t for t in range(e.n_steps) if gap_end + 500 < e.audio_end[t] < gap_end + 30000]
    assert len(steps) >= 5
    for t in steps[:: max(1, len(steps) // 4)]:
        end = first + int(e.audio_end[t])  # device counter, exclusive
        st = frontend.StreamingFrontend(fcfg.without_normalization(), 4, 32000, dtype="uint16")
        for block, idx, tt in blocks:
            n = min(block.shape[0], end - idx)
            if n <= 0:
                break
            st.push(block[:n], first_sample_index=idx, capture_time=tt)
        w = st.window()
        assert w.end_sample == end and w.gap_samples > 0 and w.real_fraction < 1.0
        np.testing.assert_allclose(e.raw_spec[t], w.spectrogram, rtol=1e-5, atol=1e-4)


def test_episodes_must_share_the_runs_adc_calibration_and_control_rate(tmp_path: Path) -> None:
    cfg = ModelConfig.tiny()
    _gap_episode(tmp_path / "a.h5", {"adc_bias": 2100, "adc_scale": 2400})
    fcfg = make_frontend_config(cfg, {"adc_bias": 2061, "adc_scale": 2400})
    with pytest.raises(ValueError, match=r"a\.h5: metadata adc_bias=2100 differs .*=2061"):
        load_episode_data(tmp_path / "a.h5", cfg, fcfg)
    _gap_episode(tmp_path / "b.h5", {}, control_rate_hz=20.0)
    with pytest.raises(
        ValueError, match=r"b\.h5: control_rate_hz 20.0 differs .* 30.0.*--control-rate 20"
    ):
        load_episode_data(tmp_path / "b.h5", cfg, fcfg)
    e = load_episode_data(tmp_path / "b.h5", ModelConfig.tiny(control_rate_hz=20.0), fcfg)
    assert e.n_steps == 80
    with pytest.raises(ValueError, match="control_rate_hz must be a positive number, got 0"):
        ModelConfig.tiny(control_rate_hz=0)


def test_training_images_equal_serving_preprocessing(episodes: Path) -> None:
    """Without augmentation a batch holds exactly what serving feeds the vision encoder:
    ``imaging.preprocess`` (resize short side, centre crop, float 0..255) of the decoded JPEG,
    at the frames ``runtime.frame_indices`` picks for the step's time."""
    from ht_service.imaging import preprocess
    from ht_service.runtime import frame_indices

    cfg = ModelConfig.tiny("vision_only", image=ImageSpec(resize_short=40, crop=36))
    path = episodes / "ep_0001.h5"
    e = load_episode_data(path, cfg, None)
    norm = compute_normalization([e], TCFG, None)
    ds = StepDataset([e], cfg, norm, TCFG)
    rows = np.array([0, 7, 30])
    b = ds.batch(rows, augment=False)
    with EpisodeReader(path) as r:
        _, idx = frame_indices(r.frame_times_s, r.step_times_s, cfg.frame_offsets, 30.0)
        for k, t in enumerate(rows):
            want = np.stack([preprocess(r.frame(int(i)), cfg.image) for i in idx[t]])
            assert b["images"][k].dtype == torch.float32
            np.testing.assert_array_equal(b["images"][k].numpy(), want)


def test_a_frame_that_does_not_decode_names_the_episode_and_frame(tmp_path: Path) -> None:
    import h5py

    path = tmp_path / "bad.h5"
    _gap_episode(path, {})
    with h5py.File(path, "r+") as f:  # a middle frame: validation only decodes the ends
        f["frames/jpeg"][40] = np.frombuffer(b"not a jpeg", np.uint8)
    cfg = ModelConfig.tiny("vision_only")
    e = load_episode_data(path, cfg, None)
    ds = StepDataset([e], cfg, compute_normalization([e], TCFG, None), TCFG)
    with pytest.raises(ValueError, match=r"bad\.h5: frame 40 does not decode"):
        ds.batch(np.array([40]))
