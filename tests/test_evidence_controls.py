"""The evidence run's audio controls: contact-free synthesis keeps everything but the
contact, and the shuffled control streams another recorded episode's audio, sample for sample,
on the rollout's own clock. (No MuJoCo here: the closed loop is exercised by the smoke run.)"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from client.interfaces import AudioBlock, CameraFrame, SensorPacket
from client.sim.audio import AudioModel, ContactAudioSynth, band_energy, decode_counts
from ht_service.episodes import EpisodeWriter
from ht_service.evidence.rollout import AUDIO_CONDITIONS, DonorAudio, rollout


def _render(model: AudioModel, force: float, slip: float, steps: int = 90) -> np.ndarray:
    """`steps` physics steps of pressing with `force` N and sliding at `slip` m/s."""
    synth = ContactAudioSynth(model, samples_per_step=32, seed=3)
    for i in range(steps):
        f = force if i >= 10 else 0.0
        synth.add_step(f, slip if f else 0.0, 0.05 if i == 10 else 0.0, 0.5)
    return decode_counts(synth.render(), model)


def test_no_contact_synthesis_removes_the_contact_and_keeps_the_rest():
    model = AudioModel(randomize=False)
    quiet = dataclasses.replace(model, contact_scale=0.0)
    rate = model.rate_hz
    band = model.friction_band_hz
    touching = band_energy(_render(model, 15.0, 0.05), rate, band)
    free = band_energy(_render(model, 0.0, 0.0), rate, band)
    controlled = band_energy(_render(quiet, 15.0, 0.05), rate, band)
    assert touching > 5 * free  # the contact is what the microphone hears in that band
    assert controlled == pytest.approx(free, rel=0.25)  # ... and the control takes it away
    # hum and ambient stay: the contact-free signal is not silence
    assert np.std(_render(quiet, 15.0, 0.05)) > 0.5 * np.std(_render(model, 0.0, 0.0))


def _write_donor(path, n_samples: int, channels: int = 4) -> np.ndarray:
    audio = np.arange(n_samples * channels, dtype=np.int64).reshape(n_samples, channels) % 65535
    audio = audio.astype(np.uint16)
    with EpisodeWriter(
        path, task="spoon", setting="train", audio_rate_hz=32000, audio_channels=channels,
        audio_dtype="uint16",
    ) as w:  # fmt: skip
        w.add_audio(audio, 0, 0.0)
        w.add_step(0.0, np.eye(4))
        w.finish(success=True, reward=1.0)
    return audio


def test_donor_audio_replaces_the_samples_and_keeps_the_rollouts_clock(tmp_path):
    donor = _write_donor(tmp_path / "spoon_train_00003.h5", 1000)
    swap = DonorAudio(tmp_path / "spoon_train_00003.h5", channels=4, dtype="uint16")
    own = np.full((600, 4), 2061, dtype=np.uint16)
    frame = CameraFrame(b"\xff\xd8", 0.5, 3)
    out = swap(SensorPacket(audio=[AudioBlock(own, 16000, 0.5)], frames=[frame]))
    (block,) = out.audio
    assert np.array_equal(block.samples, donor[:600])
    assert (block.first_sample_index, block.capture_time_s) == (16000, 0.5)  # the rollout's
    assert out.frames == [frame]  # the camera is the rollout's own
    # the next block continues the donor and loops past its end
    (block,) = swap(SensorPacket(audio=[AudioBlock(own, 16600, 0.51875)])).audio
    assert np.array_equal(block.samples[:400], donor[600:])
    assert np.array_equal(block.samples[400:], donor[:200])
    with pytest.raises(ValueError, match=r"need \(n, 2\)"):
        DonorAudio(tmp_path / "spoon_train_00003.h5", channels=2, dtype="uint16")
    with pytest.raises(ValueError, match="dtype uint16, need int16"):
        DonorAudio(tmp_path / "spoon_train_00003.h5", channels=4, dtype="int16")


def test_rollout_names_the_bad_audio_condition():
    assert AUDIO_CONDITIONS == ("real", "shuffled", "no_contact")
    with pytest.raises(ValueError, match="audio must be one of"):
        rollout(None, 0, "train", "http://127.0.0.1:1", audio="reversed")
    with pytest.raises(ValueError, match="needs donor episodes"):
        rollout(None, 0, "train", "http://127.0.0.1:1", audio="shuffled", donors=[])


class _Reached(Exception):
    pass


class _TaskBeforeReset:
    """A task as `rollout` gets it: reset not yet called, so no sensors exist."""

    name = "spoon"
    sensors = None

    def __init__(self) -> None:
        self.audio_model = AudioModel()
        self.seen_scale = None

    def reset(self, seed: int, setting: str) -> None:
        self.seen_scale = self.audio_model.contact_scale
        raise _Reached


def test_controls_are_set_up_before_the_episode_resets_and_undone_after(tmp_path):
    _write_donor(tmp_path / "spoon_train_00001.h5", 100)
    task = _TaskBeforeReset()
    with pytest.raises(_Reached):  # the donor was opened from the task's audio model
        rollout(task, 7, "train", "http://127.0.0.1:1", audio="shuffled",
                donors=[tmp_path / "spoon_train_00001.h5"])  # fmt: skip
    assert task.seen_scale == 1.0
    with pytest.raises(_Reached):
        rollout(task, 7, "train", "http://127.0.0.1:1", audio="no_contact")
    assert task.seen_scale == 0.0 and task.audio_model.contact_scale == 1.0  # restored
