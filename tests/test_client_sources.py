"""Sensor sources: sample-counter timestamps and overflow accounting, the rate fallback, and
episode replay through a real episode file."""

from __future__ import annotations

import numpy as np
import pytest

from client.clocks import ManualClock
from client.sources import CombinedSensors
from client.sources.audio import BlockStamper, choose_rate, import_sounddevice
from client.sources.replay import EpisodeReplay
from ht_service.episodes import EpisodeWriter
from ht_service.imaging import encode_jpeg

RATE = 32000


def test_timestamps_come_from_the_sample_counter_not_callback_jitter() -> None:
    st = BlockStamper(RATE, input_latency_s=0.004)
    block = 320  # 10 ms
    jitter = [0.0, 0.003, -0.002, 0.004, 0.0, -0.001]
    stamps = [st.stamp(block, 1.0 + (k + 1) * 0.01 + j, False) for k, j in enumerate(jitter)]
    first_t = 1.0 + 0.01 - 0.01 - 0.004  # first callback time - block - latency
    for k, (idx, t) in enumerate(stamps):
        assert idx == k * block
        assert t == pytest.approx(first_t + k * 0.01, abs=1e-12)  # no jitter in the times


def test_overflow_is_counted_and_the_counter_skips_the_lost_input() -> None:
    st = BlockStamper(RATE)
    st.stamp(320, 0.01, False)
    st.stamp(320, 0.02, False)
    # The host dropped 30 ms of input: the next block arrives 30 ms late with the flag set.
    idx, t = st.stamp(320, 0.06, True)
    assert st.overflows == 1
    assert idx == 640 + 960 and st.gap_samples == 960
    assert t == pytest.approx(idx / RATE)
    # A flagged block that is on time loses nothing.
    idx2, _ = st.stamp(320, 0.07, True)
    assert idx2 == idx + 320 and st.overflows == 2 and st.gap_samples == 960


class _Device:
    """What choose_rate needs of sounddevice: a device that only runs at 48 kHz."""

    def check_input_settings(self, device, channels, dtype, samplerate):
        if samplerate != 48000:
            raise ValueError(f"Invalid sample rate {samplerate}")

    def query_devices(self, device, kind):
        return {"name": "usb-mic", "default_samplerate": 48000.0}


def test_rate_falls_back_to_the_native_rate() -> None:
    assert choose_rate(_Device(), None, 4, "int16", 48000) == 48000
    assert choose_rate(_Device(), None, 4, "int16", 32000) == 48000


def test_missing_sounddevice_is_a_clear_error() -> None:
    try:
        import sounddevice  # noqa: F401
    except (ImportError, OSError):
        with pytest.raises(RuntimeError, match="sounddevice"):
            import_sounddevice()
    else:
        pytest.skip("sounddevice and PortAudio are installed here")


def _write_episode(path, n_blocks: int = 30, block: int = 1067, first: int = 5000) -> np.ndarray:
    rng = np.random.default_rng(0)
    audio = rng.integers(0, 4096, size=(n_blocks * block, 4)).astype(np.uint16)
    jpeg = encode_jpeg(np.zeros((48, 64, 3), np.uint8))
    with EpisodeWriter(
        path, task="t", setting="train", audio_rate_hz=RATE, audio_channels=4, audio_dtype="uint16"
    ) as w:
        for k in range(n_blocks):
            w.add_audio(
                audio[k * block : (k + 1) * block], first + k * block, 10.0 + k * block / RATE
            )
        for k in range(30):
            w.add_frame(jpeg, 10.0 + k / 30)
        w.add_step(10.0, np.eye(4), np.zeros(6))
        w.finish(success=True)
    return audio


def test_episode_replay_reproduces_the_recorded_stream(tmp_path) -> None:
    audio = _write_episode(tmp_path / "ep.h5")
    clock = ManualClock(100.0)
    replay = EpisodeReplay(tmp_path / "ep.h5", clock)
    assert (replay.audio_rate_hz, replay.audio_channels, replay.audio_dtype) == (RATE, 4, "uint16")
    got_audio, got_frames = [], []
    while not replay.finished:
        clock.advance(1 / 30)
        packet = replay.poll()
        got_audio += packet.audio
        got_frames += packet.frames
        assert clock.now() < 110
    samples = np.concatenate([b.samples for b in got_audio])
    np.testing.assert_array_equal(samples, audio)
    # Device counter kept; capture times shifted so the episode starts at the replay's start.
    assert got_audio[0].first_sample_index == 5000 and got_audio[0].capture_time_s == pytest.approx(
        100.0
    )
    idx = [b.first_sample_index for b in got_audio]
    lens = [len(b.samples) for b in got_audio]
    assert all(i + n == j for i, n, j in zip(idx, lens, idx[1:], strict=False))
    for b in got_audio:
        assert b.capture_time_s == pytest.approx(
            100.0 + (b.first_sample_index - 5000) / RATE, abs=1e-6
        )
        assert b.capture_time_s <= clock.now()
    assert [f.index for f in got_frames] == list(range(30))
    assert got_frames[3].capture_time_s == pytest.approx(100.0 + 3 / 30)
    replay.close()


def test_combined_sensors(tmp_path) -> None:
    _write_episode(tmp_path / "a.h5")
    clock = ManualClock()
    a = EpisodeReplay(tmp_path / "a.h5", clock)
    c = EpisodeReplay(tmp_path / "a.h5", clock)
    both = CombinedSensors(a, c)
    clock.advance(0.5)
    packet = both.poll()
    assert packet.audio and packet.frames
    assert both.audio_rate_hz == RATE and both.camera_rate_hz == 30.0
    both.close()


def test_episode_replay_sends_recorded_gaps_as_counter_jumps(tmp_path) -> None:
    """Rows the recorder filled for dropped input are not replayed as samples: the counter jumps
    over them as it did live, so the server's frontend sees (and reports) the same gap."""
    rng = np.random.default_rng(1)
    blocks = []
    with EpisodeWriter(
        tmp_path / "g.h5", task="t", setting="s", audio_rate_hz=RATE, audio_channels=4,
        audio_dtype="int16",
    ) as w:  # fmt: skip
        idx = 100
        for k in range(12):
            if k in (4, 9):
                idx += 500 + 50 * k  # dropped input
            b = rng.integers(-3000, 3000, size=(800, 4)).astype(np.int16)
            w.add_audio(b, idx, 1.0 + (idx - 100) / RATE)
            blocks.append((idx, b))
            idx += 800
        w.add_frame(encode_jpeg(np.zeros((8, 8, 3), np.uint8)), 1.0)
        w.add_step(1.0, np.eye(4), np.zeros(6))
    clock = ManualClock(50.0)
    replay = EpisodeReplay(tmp_path / "g.h5", clock)
    got = []
    while not replay.finished:
        clock.advance(0.013)  # poll boundaries fall inside and across the gaps
        got += replay.poll().audio
    replay.close()
    # every sample sent is a recorded one, at its recorded counter, none of the fill
    sent = {}
    for blk in got:
        for i, row in enumerate(blk.samples):
            sent[blk.first_sample_index + i] = row
        assert blk.capture_time_s == pytest.approx(50.0 + (blk.first_sample_index - 100) / RATE)
    recorded = {i0 + i: row for i0, b in blocks for i, row in enumerate(b)}
    assert sorted(sent) == sorted(recorded)
    for k, row in recorded.items():
        np.testing.assert_array_equal(sent[k], row)


def test_recorder_keeps_the_sensors_adc_calibration(tmp_path) -> None:
    """A uint16 source's ADC bias/scale go into the episode: training decodes with them and the
    recorder fills dropped input with the bias (decoded zero), not the frontend's default."""
    from client.runner import open_writer
    from ht_service.episodes import EpisodeReader

    class Adc:
        audio_rate_hz, audio_channels, audio_dtype, camera_rate_hz = 1000, 1, "uint16", 30.0
        adc_bias, adc_scale = 1800.0, 1500.0

    w = open_writer(tmp_path / "a.h5", Adc(), task="t", setting="s", control_rate_hz=30.0,
                    metadata={"source": "test"})  # fmt: skip
    w.add_audio(np.full((5, 1), 2500, np.uint16), 0, 0.0)
    w.add_audio(np.full((5, 1), 2500, np.uint16), 8, 0.008)
    w.add_step(0.0, np.eye(4))
    w.finish()
    with EpisodeReader(tmp_path / "a.h5") as r:
        assert r.meta["metadata"] == {"source": "test", "adc_bias": 1800.0, "adc_scale": 1500.0}
        np.testing.assert_array_equal(r.audio[5:8, 0], 1800)
