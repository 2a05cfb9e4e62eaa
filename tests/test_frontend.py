"""The audio frontend against its references (librosa, torchaudio, a plain numpy AVID recipe),
streaming against batch, and every kind of bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ht_service import frontend as fe
from ht_service.frontend import FrontendConfig, StreamingFrontend

PAPER = FrontendConfig.preset("paper16k")
AVID = FrontendConfig.preset("avid24k")
BYOLA = FrontendConfig.preset("byola16k")
RNG = np.random.default_rng(1234)


# -- signals -----------------------------------------------------------------------------------


def _signals(n: int, rate: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    t = np.arange(n) / rate
    f0, f1 = 40.0, 0.48 * rate
    chirp = np.sin(2 * np.pi * (f0 * t + (f1 - f0) / (2 * t[-1]) * t**2))
    taps = np.zeros(n)
    for k in range(0, n, n // 7):
        m = min(400, n - k)
        taps[k : k + m] += np.exp(-np.arange(m) / 40.0) * np.sin(np.arange(m) * 0.9)
    impulses = np.zeros(n)
    impulses[:: n // 11] = 0.9
    return {
        "noise": 0.1 * rng.standard_normal(n),
        "chirp": 0.5 * chirp,
        "taps": taps * 0.5 + 1e-4 * rng.standard_normal(n),
        "impulses": impulses,
        "silence": np.zeros(n),
        "clipped": np.clip(2.0 * rng.standard_normal(n), -1.0, 1.0),
        "dc": 0.3 + 0.01 * rng.standard_normal(n),
    }


def _grid_frames(y: np.ndarray, m: int, cfg: FrontendConfig) -> np.ndarray:
    """Samples [first*hop, last*hop + n_fft) of the window ending at model sample m (zeros
    before the start): the frames the non-centred definition uses."""
    hop, n_fft, t = cfg.hop_length, cfg.n_fft, cfg.n_frames
    last = (m - n_fft) // hop
    first = last - t + 1
    lead = max(0, -first * hop)
    yy = np.concatenate([np.zeros(lead), y[:m]])
    return yy[first * hop + lead : last * hop + n_fft + lead]


def _librosa_paper(seg: np.ndarray) -> np.ndarray:
    librosa = pytest.importorskip("librosa")
    s = np.abs(librosa.stft(seg, n_fft=1024, hop_length=160, center=False, window="hann")) ** 2
    mel = librosa.feature.melspectrogram(
        S=s, sr=16000, n_mels=128, fmin=0.0, fmax=8000.0, htk=True, norm=None
    )
    return librosa.power_to_db(mel, ref=1.0, amin=1e-10, top_db=100.0).T


# -- config ------------------------------------------------------------------------------------


def test_presets_have_documented_shapes() -> None:
    assert PAPER.shape == (1, 200, 128) and PAPER.model_rate_hz == 16000
    assert AVID.shape == (1, 200, 257) and AVID.model_rate_hz == 24000
    assert AVID.window_samples == 48000 and AVID.norm_eps == 1e-5
    assert BYOLA.shape == (1, 200, 64) and (BYOLA.f_min, BYOLA.f_max) == (60.0, 7800.0)
    assert PAPER.span_samples == 199 * 160 + 1024
    mean, std = fe.avid_norm_stats()
    assert len(mean) == len(std) == 257
    assert mean[0] == pytest.approx(-13.771523475646973)
    assert FrontendConfig.preset() == PAPER


@pytest.mark.parametrize("name", fe.PRESETS)
def test_config_round_trips_losslessly(name: str) -> None:
    cfg = FrontendConfig.preset(name)
    d = cfg.to_dict()
    back = FrontendConfig.from_dict(json.loads(json.dumps(d)))
    assert back == cfg
    assert back.to_dict() == d
    assert FrontendConfig.from_json(cfg.to_json()) == cfg
    mean = RNG.standard_normal(cfg.n_bins)
    normed = cfg.with_normalization(mean, np.abs(mean) + 1.0)
    assert FrontendConfig.from_dict(json.loads(json.dumps(normed.to_dict()))) == normed
    assert normed != cfg.without_normalization() or cfg.norm_mean is None


def test_config_pickles_and_hashes() -> None:
    import copy
    import pickle

    for cfg in (PAPER, AVID, BYOLA):
        back = pickle.loads(pickle.dumps(cfg))
        assert back == cfg and hash(back) == hash(cfg)
        assert copy.deepcopy(cfg) == cfg
        assert back.n_bins == cfg.n_bins
    assert len({PAPER, FrontendConfig.preset("paper16k"), AVID}) == 2


def test_with_normalization_applies_per_bin() -> None:
    x = (RNG.standard_normal((40000, 2)) * 3000).astype(np.int16)
    plain = fe.spectrogram(x, 32000, PAPER)
    mean = np.linspace(-50, 10, 128)
    std = np.linspace(5, 20, 128)
    normed = fe.spectrogram(x, 32000, PAPER.with_normalization(mean, std))
    np.testing.assert_allclose(
        normed, (plain - mean.astype(np.float32)) / std.astype(np.float32), atol=1e-5
    )
    with pytest.raises(ValueError, match="expected 128"):
        PAPER.with_normalization(mean[:5], std[:5])


@pytest.mark.parametrize(
    ("changes", "exc", "needle"),
    [
        ({"hop_length": 0}, ValueError, "hop_length=0"),
        ({"f_max": 9000.0}, ValueError, "f_max=9000"),
        ({"win_length": 2048}, ValueError, "win_length=2048"),
        ({"n_fft": 1023}, ValueError, "n_fft=1023"),
        ({"n_frames": 0}, ValueError, "n_frames=0"),
        ({"f_min": 9000.0, "f_max": 8000.0}, ValueError, "f_max=8000"),
        ({"mel_scale": "bark"}, ValueError, "mel_scale='bark'"),
        ({"hop_length": 1.5}, TypeError, "hop_length=1.5"),
        ({"top_db": float("nan")}, ValueError, "top_db=nan"),
        ({"amin": 0.0}, ValueError, "amin=0"),
        ({"norm_mean": (0.0,) * 3, "norm_std": (1.0,) * 3}, ValueError, "expected 128"),
        ({"center": True}, ValueError, "window_samples=None"),
        ({"model_rate_hz": 0}, ValueError, "model_rate_hz=0"),
    ],
)
def test_impossible_configs_are_rejected(changes: dict, exc: type, needle: str) -> None:
    d = PAPER.to_dict()
    d.update(changes)
    with pytest.raises(exc, match=needle.replace("(", r"\(")):
        FrontendConfig.from_dict(d)


def test_from_dict_rejects_unknown_keys_and_versions() -> None:
    with pytest.raises(ValueError, match="unknown keys"):
        FrontendConfig.from_dict({**PAPER.to_dict(), "n_ffts": 3})
    with pytest.raises(ValueError, match="version=2"):
        FrontendConfig.from_dict({**PAPER.to_dict(), "version": 2})
    with pytest.raises(TypeError):
        FrontendConfig.from_dict([1, 2])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="preset name='nope'"):
        FrontendConfig.preset("nope")


# -- librosa / torchaudio / numpy parity -------------------------------------------------------


@pytest.mark.parametrize("kind", ["noise", "chirp", "taps", "impulses", "silence", "clipped", "dc"])
def test_paper16k_matches_librosa(kind: str) -> None:
    n = 40000
    y = _signals(n, 16000)[kind].astype(np.float32)
    ours = fe.spectrogram(y, 16000, PAPER)[0]
    ref = _librosa_paper(_grid_frames(y, n, PAPER).astype(np.float32))
    assert ours.shape == ref.shape == (200, 128)
    assert np.abs(ours - ref).max() < 1e-3


def test_paper16k_from_32k_int16_matches_librosa_on_our_resampled_signal() -> None:
    x = (RNG.standard_normal((70001, 4)) * 4000).astype(np.int16)
    mono = (x.astype(np.float32) / 32768).mean(axis=1, dtype=np.float32)
    y = fe.resample(mono, 32000, 16000)
    m = fe.model_samples_complete(len(x), 32000, PAPER)
    assert m == (len(x) - 13) // 2
    ours = fe.spectrogram(x, 32000, PAPER)[0]
    ref = _librosa_paper(_grid_frames(y, m, PAPER).astype(np.float32))
    assert np.abs(ours - ref).max() < 1e-3


@pytest.mark.parametrize(("a", "b"), [(32000, 16000), (32000, 24000), (48000, 16000)])
def test_resample_matches_torchaudio(a: int, b: int) -> None:
    torch = pytest.importorskip("torch")
    ta = pytest.importorskip("torchaudio")
    x = _signals(9001, a)["noise"].astype(np.float32) + _signals(9001, a)["chirp"].astype(
        np.float32
    )
    ref = ta.functional.resample(torch.from_numpy(x), a, b).numpy()
    ours = fe.resample(x, a, b)
    assert ours.shape == ref.shape
    assert np.abs(ours - ref).max() < 1e-5


@pytest.mark.parametrize(("a", "b"), [(32000, 16000), (32000, 24000), (48000, 16000)])
def test_resample_in_blocks_equals_one_shot(a: int, b: int) -> None:
    x = _signals(20011, a)["chirp"].astype(np.float32)
    whole = fe.resample(x, a, b)
    r = fe.Resampler(a, b)
    sizes = np.random.default_rng(a + b).integers(1, 1500, size=200)
    parts, pos = [], 0
    for s in sizes:
        if pos >= len(x):
            break
        parts.append(r.push(x[pos : pos + s]))
        pos += s
    parts.append(r.push(x[pos:]))
    parts.append(r.finish())
    streamed = np.concatenate(parts)
    assert streamed.shape == whole.shape
    assert np.abs(streamed - whole).max() <= 1e-6


def test_paper16k_matches_torchaudio_pipeline() -> None:
    torch = pytest.importorskip("torch")
    ta = pytest.importorskip("torchaudio")
    x = (RNG.standard_normal((66000, 4)) * 3000).astype(np.int16)
    mono = torch.from_numpy(x.astype(np.float32) / 32768).mean(dim=1)
    y = ta.functional.resample(mono, 32000, 16000).numpy()
    m = fe.model_samples_complete(len(x), 32000, PAPER)
    seg = torch.from_numpy(_grid_frames(y, m, PAPER).astype(np.float64))
    mel = ta.transforms.MelSpectrogram(
        16000,
        n_fft=1024,
        hop_length=160,
        f_min=0.0,
        f_max=8000.0,
        n_mels=128,
        center=False,
        mel_scale="htk",
        norm=None,
    ).double()
    ref = ta.transforms.AmplitudeToDB("power", top_db=100.0)(mel(seg)).numpy().T
    ours = fe.spectrogram(x, 32000, PAPER)[0]
    assert np.abs(ours - ref).max() < 1e-3


def _numpy_avid(y24: np.ndarray) -> np.ndarray:
    """AVID's AudioSet recipe in plain numpy: last 48 000 samples, centred reflect-padded
    STFT (n_fft 1024, hop 240, periodic Hann), power, bin 0 + pairs, first 200 frames,
    power_to_db(top_db=100), (x - mean) / (std + 1e-5)."""
    w = y24[-48000:].astype(np.float64)
    p = np.pad(w, 512, mode="reflect")
    win = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(1024) / 1024)
    frames = np.stack([p[i * 240 : i * 240 + 1024] for i in range(201)])
    power = np.abs(np.fft.rfft(frames * win, axis=1)) ** 2
    pooled = np.concatenate([power[:, :1], power[:, 1:].reshape(201, 256, 2).mean(axis=2)], 1)
    pooled = pooled[:200]
    db = 10 * np.log10(np.maximum(1e-10, pooled))
    db = np.maximum(db, db.max() - 100.0)
    mean, std = (np.array(v) for v in fe.avid_norm_stats())
    return (db - mean) / (std + 1e-5)


@pytest.mark.parametrize("kind", ["noise", "chirp", "taps", "silence"])
def test_avid24k_matches_numpy_recipe(kind: str) -> None:
    y = _signals(50000, 24000)[kind].astype(np.float32)
    ours = fe.spectrogram(y, 24000, AVID)[0]
    ref = _numpy_avid(y)
    assert ours.shape == ref.shape == (200, 257)
    assert np.abs(ours - ref).max() < 1e-4


def test_avid24k_from_32k_capture_and_librosa_stft() -> None:
    librosa = pytest.importorskip("librosa")
    x = (RNG.standard_normal((70000, 4)) * 3000).astype(np.int16)
    mono = (x.astype(np.float32) / 32768).mean(axis=1, dtype=np.float32)
    y = fe.resample(mono, 32000, 24000)
    m = fe.model_samples_complete(len(x), 32000, AVID)
    ours = fe.spectrogram(x, 32000, AVID)[0]
    np.testing.assert_allclose(ours, _numpy_avid(y[:m]), atol=1e-4)
    # librosa's own centred STFT agrees with the numpy recipe's frames (AVID used librosa).
    s = np.abs(librosa.stft(y[m - 48000 : m], n_fft=1024, hop_length=240, pad_mode="reflect")) ** 2
    pooled = np.concatenate([s[:1], s[1:].reshape(256, 2, -1).mean(1)], 0)[:, :200]
    ref = librosa.power_to_db(pooled, top_db=100)
    mean, std = (np.array(v) for v in fe.avid_norm_stats())
    ref = (ref.T - mean) / (std + 1e-5)
    assert np.abs(ours - ref).max() < 1e-3


def test_byola16k_is_ln_mel_like_byol_a() -> None:
    librosa = pytest.importorskip("librosa")
    y = _signals(40000, 16000)["taps"].astype(np.float32)
    ours = fe.spectrogram(y, 16000, BYOLA)[0]
    seg = _grid_frames(y, 40000, BYOLA)
    s = np.abs(librosa.stft(seg, n_fft=1024, hop_length=160, center=False)) ** 2
    mel = librosa.feature.melspectrogram(
        S=s, sr=16000, n_mels=64, fmin=60.0, fmax=7800.0, htk=True, norm=None
    )
    ref = np.log(mel + np.finfo(np.float32).eps).T
    assert ours.shape == (200, 64)
    assert np.abs(ours - ref).max() < 1e-4


# -- decoding ----------------------------------------------------------------------------------


def test_dtypes_decode_to_the_same_signal() -> None:
    f = (RNG.standard_normal((40000, 2)) * 0.2).clip(-0.99, 0.99).astype(np.float32)
    i16 = np.round(f * 32768).astype(np.int16)
    i32 = i16.astype(np.int32) * 65536
    u16 = np.round(i16.astype(np.float64) / 32768 * 2400 + 2061).astype(np.uint16)
    ref = fe.spectrogram(i16.astype(np.float32) / 32768, 32000, PAPER)
    np.testing.assert_allclose(fe.spectrogram(i16, 32000, PAPER), ref, atol=1e-3)
    np.testing.assert_allclose(fe.spectrogram(i32, 32000, PAPER), ref, atol=1e-3)
    u16_ref = fe.spectrogram(
        ((u16.astype(np.float64) - 2061) / 2400).astype(np.float32), 32000, PAPER
    )
    np.testing.assert_allclose(fe.spectrogram(u16, 32000, PAPER), u16_ref, atol=1e-3)
    other = FrontendConfig.from_dict({**PAPER.to_dict(), "adc_bias": 0.0, "adc_scale": 1.0})
    assert not np.allclose(fe.spectrogram(u16, 32000, other), u16_ref, atol=1.0)


def test_channel_mask_leaves_out_a_dead_mic() -> None:
    x = (RNG.standard_normal((40000, 4)) * 3000).astype(np.int16)
    x[:, 3] = 32767
    masked = fe.spectrogram(x, 32000, PAPER, channel_mask=[True, True, True, False])
    np.testing.assert_array_equal(masked, fe.spectrogram(x[:, :3].copy(), 32000, PAPER))
    assert not np.allclose(fe.spectrogram(x, 32000, PAPER), masked, atol=0.1)
    mono = fe.spectrogram(x[:, 0].copy(), 32000, PAPER)
    one = fe.spectrogram(x, 32000, PAPER, channel_mask=[True, False, False, False])
    np.testing.assert_array_equal(mono, one)


# -- batch and streaming -----------------------------------------------------------------------


@pytest.mark.parametrize("cfg", [PAPER, AVID, BYOLA], ids=lambda c: c.name)
def test_stream_equals_batch_at_every_tick(cfg: FrontendConfig) -> None:
    x = (RNG.standard_normal((80000, 4)) * 2000).astype(np.int16)
    x[30000:31000] *= 8
    st = StreamingFrontend(cfg, channels=4, rate=32000, dtype="int16")
    ends, got = [], []
    pos = 0
    for i, size in enumerate([1067, 1066, 1067] * 25):
        st.push(x[pos : pos + size], first_sample_index=pos, capture_time=pos / 32000)
        pos += size
        if i % 9 == 0:
            w = st.window()
            assert w.end_sample == pos
            ends.append(pos)
            got.append(w.spectrogram)
    batch = fe.spectrogram_batch(x, 32000, cfg, ends)
    assert batch.shape == (len(ends), 1, 200, cfg.n_bins)
    for g, b in zip(got, batch, strict=True):
        assert np.abs(g - b).max() <= 1e-5
    one = fe.spectrogram(x[: ends[-1]], 32000, cfg)
    np.testing.assert_array_equal(one, batch[-1])
    np.testing.assert_array_equal(fe.spectrogram_batch(x, 32000, cfg, ends, threads=1), batch)


@pytest.mark.parametrize("cfg", [PAPER, AVID], ids=lambda c: c.name)
def test_window_at_an_earlier_end_equals_batch(cfg: FrontendConfig) -> None:
    """A server ends the window at a frame's capture time although newer audio has arrived."""
    # long enough that the stream has dropped its oldest samples
    x = (RNG.standard_normal((420000, 4)) * 2000).astype(np.int16)
    x[410000:411000] *= 8
    st = StreamingFrontend(cfg, channels=4, rate=32000, dtype="int16", history_s=0.5)
    pos = 0
    while pos < len(x):
        size = min(1067, len(x) - pos)
        st.push(x[pos : pos + size], first_sample_index=pos, capture_time=pos / 32000)
        pos += size
    earliest = st.earliest_end_sample
    assert 0 < earliest <= pos - 16000  # at least history_s = 0.5 s retained
    ends = [pos, pos - 1, pos - 1067, pos - 9000, earliest + 1, earliest]
    batch = fe.spectrogram_batch(x, 32000, cfg, ends)
    newest = st.window()
    for e, b in zip(ends, batch, strict=True):
        w = st.window(end_sample=e)
        assert w.end_sample == e
        assert w.real_fraction == 1.0
        np.testing.assert_array_equal(w.spectrogram, b)
    # An earlier window differs from the newest one (the test would pass vacuously otherwise).
    assert np.abs(st.window(end_sample=pos - 9000).spectrogram - newest.spectrogram).max() > 1.0
    # Reading an earlier window leaves the stream's current window unchanged.
    np.testing.assert_array_equal(st.window().spectrogram, newest.spectrogram)
    with pytest.raises(ValueError, match=f"end_sample={earliest - 1}"):
        st.window(end_sample=earliest - 1)
    with pytest.raises(ValueError, match=f"end_sample={pos + 1}"):
        st.window(end_sample=pos + 1)
    with pytest.raises(ValueError, match="end_sample=-5"):
        st.window(end_sample=-5)
    with pytest.raises(TypeError, match=r"end_sample=1\.5"):
        st.window(end_sample=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="history_s=-1"):
        StreamingFrontend(cfg, channels=4, rate=32000, history_s=-1)


def test_window_at_an_earlier_end_counts_gaps() -> None:
    st = StreamingFrontend(PAPER, channels=1, rate=16000, dtype="float32", history_s=1.0)
    y = (RNG.standard_normal(60000) * 0.1).astype(np.float32)
    st.push(y[:40000], first_sample_index=0)
    st.push(y[40000:], first_sample_index=43000)  # a 3000-sample gap
    w = st.window(end_sample=42000)  # ends inside the gap (its last frame ends at 41984)
    ref = StreamingFrontend(PAPER, channels=1, rate=16000, dtype="float32")
    ref.push(y[:40000], first_sample_index=0)
    ref.push(np.zeros(1, np.float32), first_sample_index=41999)
    r = ref.window()
    assert (w.end_sample, w.gap_samples) == (42000, r.gap_samples) == (42000, 1984)
    assert w.real_fraction == pytest.approx(r.real_fraction)
    np.testing.assert_array_equal(w.spectrogram, r.spectrogram)


def test_real_fraction_and_gap_accounting() -> None:
    st = StreamingFrontend(PAPER, channels=1, rate=16000, dtype="float32")
    w0 = st.window()
    assert w0.real_fraction == 0.0 and w0.end_sample == 0
    y = (RNG.standard_normal(40000) * 0.1).astype(np.float32)
    st.push(y[:20000], first_sample_index=100)
    st.push(y[20000:], first_sample_index=100 + 20000 + 3000)  # a 3000-sample overflow
    w = st.window()
    assert w.end_sample == 100 + 43000
    assert w.gap_samples == 3000
    span = PAPER.span_samples
    assert w.real_fraction == pytest.approx((span - 3000) / span, abs=1e-9)
    assert st.total_gap_samples == 3000
    filled = np.concatenate([y[:20000], np.zeros(3000, np.float32), y[20000:]])
    np.testing.assert_array_equal(w.spectrogram, fe.spectrogram(filled, 16000, PAPER))
    st.push(y, first_sample_index=st.next_sample_index)
    assert st.window().real_fraction == 1.0


def test_long_gap_is_cheap_and_exact() -> None:
    st = StreamingFrontend(PAPER, channels=1, rate=32000, dtype="int16")
    x = (RNG.standard_normal(3000) * 3000).astype(np.int16)
    st.push(x, first_sample_index=0)
    st.push(x, first_sample_index=10**12)  # hours of overflow: must not take hours
    w = st.window()
    assert w.end_sample == 10**12 + 3000
    assert 0 < w.real_fraction < 0.1
    filled = np.concatenate([np.zeros(200000, np.int16), x])
    np.testing.assert_array_equal(w.spectrogram, fe.spectrogram(filled, 32000, PAPER))


def test_capture_clock_fits_rate_and_start() -> None:
    st = StreamingFrontend(PAPER, channels=4, rate=32000, dtype="int16")
    true_rate, t0 = 32000 * (1 + 150e-6), 5000.25
    block = np.zeros((1067, 4), np.int16)
    rng = np.random.default_rng(3)
    with pytest.raises(ValueError, match="no block with a capture_time"):
        st.time_of_sample(0)
    for b in range(400):
        n = b * 1067
        st.push(block, first_sample_index=n, capture_time=t0 + n / true_rate + rng.normal(0, 5e-5))
    assert st.fitted_rate_hz == pytest.approx(true_rate, abs=0.5)
    assert st.time_of_sample(0) == pytest.approx(t0, abs=2e-5)
    assert st.sample_at_time(t0 + 10.0) == pytest.approx(10 * true_rate, abs=2)


# -- bad input ---------------------------------------------------------------------------------


def test_batch_bad_input() -> None:
    x = np.zeros((1000, 2), np.int16)
    with pytest.raises(TypeError, match="dtype int64"):
        fe.spectrogram(np.zeros((100, 2), np.int64), 32000, PAPER)
    with pytest.raises(TypeError, match="dtype float64"):
        fe.spectrogram(np.zeros(100), 32000, PAPER)
    with pytest.raises(TypeError, match="numpy array"):
        fe.spectrogram([0, 1, 2], 32000, PAPER)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="empty"):
        fe.spectrogram(np.zeros((0, 2), np.int16), 32000, PAPER)
    with pytest.raises(ValueError, match="shape"):
        fe.spectrogram(np.zeros((10, 2, 2), np.int16), 32000, PAPER)
    bad = np.zeros((100, 2), np.float32)
    bad[50, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite sample \\(NaN\\) at frame 50, channel 1"):
        fe.spectrogram(bad, 32000, PAPER)
    bad[50, 1] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        fe.spectrogram(bad, 32000, PAPER)
    with pytest.raises(ValueError, match="rate=0"):
        fe.spectrogram(x, 0, PAPER)
    with pytest.raises(TypeError, match="rate='32k'"):
        fe.spectrogram(x, "32k", PAPER)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"end_samples\[1\]=1001"):
        fe.spectrogram_batch(x, 32000, PAPER, [10, 1001])
    with pytest.raises(ValueError, match=r"end_samples\[0\]=-1"):
        fe.spectrogram_batch(x, 32000, PAPER, [-1])
    with pytest.raises(TypeError, match="end_samples"):
        fe.spectrogram_batch(x, 32000, PAPER, [1.5])
    with pytest.raises(ValueError, match="channel_mask"):
        fe.spectrogram(x, 32000, PAPER, channel_mask=[True])
    with pytest.raises(ValueError, match="leaves out every channel"):
        fe.spectrogram(x, 32000, PAPER, channel_mask=[False, False])
    with pytest.raises(TypeError, match="config"):
        fe.spectrogram(x, 32000, {"n_fft": 3})  # type: ignore[arg-type]
    assert fe.spectrogram_batch(x, 32000, PAPER, []).shape == (0, 1, 200, 128)


def test_stream_rejects_bad_blocks_and_keeps_its_state() -> None:
    st = StreamingFrontend(PAPER, channels=4, rate=32000, dtype="int16")
    x = (RNG.standard_normal((5000, 4)) * 3000).astype(np.int16)
    st.push(x[:3000], first_sample_index=1000, capture_time=10.0)
    before = st.window()
    cases = [
        (TypeError, "dtype float32", lambda: st.push(x[:10].astype(np.float32))),
        (ValueError, "3 channels, expected 4", lambda: st.push(x[:10, :3])),
        (ValueError, "mono", lambda: st.push(x[:10, 0])),
        (ValueError, "empty", lambda: st.push(x[:0])),
        (ValueError, "first_sample_index=3999 goes backwards", lambda: st.push(x[:10], 3999)),
        (ValueError, "first_sample_index=1000 goes backwards", lambda: st.push(x[:10], 1000)),
        (ValueError, "first_sample_index=-5", lambda: st.push(x[:10], -5)),
        (TypeError, "first_sample_index=1.5", lambda: st.push(x[:10], 1.5)),
        (ValueError, "capture_time=9.0 goes backwards", lambda: st.push(x[:10], None, 9.0)),
        (ValueError, "capture_time=nan", lambda: st.push(x[:10], None, float("nan"))),
        (TypeError, "numpy array", lambda: st.push([[1, 2, 3, 4]])),
    ]
    for exc, needle, call in cases:
        with pytest.raises(exc, match=needle):
            call()
        after = st.window()
        assert after.end_sample == before.end_sample == 4000
        np.testing.assert_array_equal(after.spectrogram, before.spectrogram)
        assert st.next_sample_index == 4000
    fst = StreamingFrontend(PAPER, channels=2, rate=32000, dtype="float32")
    good = np.zeros((100, 2), np.float32)
    fst.push(good)
    ref = fst.window()
    bad = good.copy()
    bad[99, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        fst.push(bad)
    np.testing.assert_array_equal(fst.window().spectrogram, ref.spectrogram)
    assert fst.next_sample_index == 100
    st.push(x[3000:], first_sample_index=4000, capture_time=11.0)  # still usable
    assert st.window().end_sample == 6000


@pytest.mark.parametrize(
    ("kwargs", "exc", "needle"),
    [
        ({"channels": 0}, ValueError, "channels=0"),
        ({"channels": 2.0}, TypeError, "channels=2.0"),
        ({"rate": -1}, ValueError, "rate=-1"),
        ({"dtype": "int64"}, TypeError, "dtype=int64"),
        ({"channel_mask": [True, False]}, ValueError, "channel_mask"),
        ({"rate": 44101}, ValueError, "too large"),
    ],
)
def test_stream_constructor_bad_input(kwargs: dict, exc: type, needle: str) -> None:
    args = {"config": PAPER, "channels": 4, "rate": 32000, "dtype": "int16", **kwargs}
    with pytest.raises(exc, match=needle):
        StreamingFrontend(**args)


def test_import_does_not_pull_heavy_modules() -> None:
    code = (
        "import sys, ht_service.frontend as f; "
        "f.spectrogram(__import__('numpy').zeros(4000, 'float32'), 16000); "
        "bad = [m for m in ('torch', 'fastapi', 'onnxruntime', 'torchaudio', 'librosa') "
        "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_bench_frontend_runs_and_reports_json() -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ht_service.bench",
            "frontend",
            "--json",
            "--repeats",
            "3",
            "--no-references",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["window_shape"] == [1, 200, 128]
    assert out["ours_full_ms"] > 0 and out["stream_tick_ms"] > 0
    assert out["tick_cheaper_than_recompute"] == pytest.approx(
        out["full_recompute_ms"] / out["stream_tick_ms"]
    )
    bad = subprocess.run(
        [sys.executable, "-m", "ht_service.bench", "nope"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "unknown benchmark" in bad.stderr


def test_non_contiguous_and_byteswapped_inputs_and_numpy_masks() -> None:
    x = (RNG.standard_normal((30000, 4)) * 3000).astype(np.int16)
    ref = fe.spectrogram(x, 32000, PAPER)
    np.testing.assert_array_equal(fe.spectrogram(np.asfortranarray(x), 32000, PAPER), ref)
    np.testing.assert_array_equal(fe.spectrogram(x.astype(">i2"), 32000, PAPER), ref)
    wide = np.zeros((30000, 8), np.int16)
    wide[:, ::2] = x
    np.testing.assert_array_equal(fe.spectrogram(wide[:, ::2], 32000, PAPER), ref)
    mask = np.array([True, True, False, True])
    np.testing.assert_array_equal(
        fe.spectrogram(x, 32000, PAPER, channel_mask=mask),
        fe.spectrogram(x[:, [0, 1, 3]].copy(), 32000, PAPER),
    )
    st = StreamingFrontend(PAPER, 4, 32000, dtype=np.int16, channel_mask=mask)
    st.push(x)
    np.testing.assert_array_equal(
        st.window().spectrogram, fe.spectrogram(x, 32000, PAPER, channel_mask=mask)
    )
