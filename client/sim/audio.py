"""Contact audio synthesised from the simulator's contact forces and slip speeds.

What a piezo contact microphone on a gripper hears, reduced to the parts a policy can use:

* impact transients: when the tool's normal force rises from (near) zero, an impulse whose size
  grows with the approach speed excites a bank of decaying resonances (the tool's modes);
* friction noise: band-passed noise with amplitude proportional to normal force x slip speed,
  roughened by a random stick-slip modulation;
* motor hum: harmonics of a fundamental that rises with the joint speeds, amplitude proportional
  to the summed joint speed (heard even in free motion, so silence is not the only "no contact"
  cue);
* sensor noise: independent white noise per channel.

Four channels see the same mechanical source with their own gains and small delays (different
mounting points), then a biased ADC turns volts into uint16 counts: ``u = bias + scale * x``
(defaults 2061 and 2400, which `ht_service.frontend` decodes as ``(u - bias) / scale``).

The synthesiser is fed one record per physics step and renders lazily, in batches, so the cost
is a few filter calls per control tick rather than per physics step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal


@dataclass(frozen=True)
class AudioModel:
    """Parameters of the synthetic microphone chain; all are documented in docs/sim.md."""

    rate_hz: int = 32_000
    channels: int = 4
    channel_gains: tuple[float, ...] = (1.0, 0.78, 0.62, 0.88)
    channel_delays: tuple[int, ...] = (0, 5, 9, 14)  # samples (0 .. 0.44 ms)
    hum_gains: tuple[float, ...] = (0.6, 1.0, 0.8, 0.5)
    adc_bias: float = 2061.0
    adc_scale: float = 2400.0
    # Impacts: impulse size = impact_gain * (approach speed + impact_floor_mps), in volts.
    impact_gain: float = 6.0
    impact_floor_mps: float = 0.01
    impact_threshold_n: float = 0.5
    mode_hz: tuple[float, ...] = (1900.0, 4300.0, 7600.0)
    mode_decay_s: tuple[float, ...] = (0.025, 0.012, 0.006)
    # Friction: amplitude = friction_gain * normal force (N) * slip speed (m/s), soft-limited.
    friction_gain: float = 0.1
    friction_band_hz: tuple[float, float] = (900.0, 9000.0)
    friction_max: float = 0.15
    # Piezo strain response: a low-frequency pulse proportional to the rate of change of the
    # normal force (pressing and releasing are heard even without sliding), soft-limited.
    pressure_gain: float = 0.0006  # V per N/s
    pressure_max: float = 0.15
    # Motor hum: amplitude = hum_gain * sum |dq| (rad/s); f0 = hum_base_hz + hum_slope * sum|dq|.
    hum_gain: float = 0.004
    hum_base_hz: float = 110.0
    hum_slope_hz: float = 60.0
    hum_max: float = 0.02
    noise_std: float = 0.0025

    def __post_init__(self) -> None:
        n = self.channels
        for name in ("channel_gains", "channel_delays", "hum_gains"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} must have {n} entries, got {getattr(self, name)}")
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        if len(self.mode_hz) != len(self.mode_decay_s):
            raise ValueError("mode_hz and mode_decay_s must have the same length")


class ContactAudioSynth:
    """Turns per-physics-step contact features into 4-channel uint16 capture samples.

    `add_step` records one physics step (`samples_per_step` samples); `render` turns everything
    recorded so far into samples. Filter and oscillator states carry across calls, so the
    output is one continuous signal however it is batched."""

    def __init__(self, model: AudioModel, samples_per_step: int, seed: int = 0) -> None:
        if samples_per_step <= 0:
            raise ValueError(f"samples_per_step must be positive, got {samples_per_step}")
        self.model = model
        self.samples_per_step = int(samples_per_step)
        self.rng = np.random.default_rng(seed)
        fs = model.rate_hz
        # Resonator bank for impacts: two-pole filters, unit-ish peak gain.
        self._modes = []
        for f, tau in zip(model.mode_hz, model.mode_decay_s, strict=True):
            r = np.exp(-1.0 / (tau * fs))
            w = 2 * np.pi * f / fs
            b = np.array([1.0 - r])
            a = np.array([1.0, -2 * r * np.cos(w), r * r])
            self._modes.append([b, a, np.zeros(2)])
        lo, hi = model.friction_band_hz
        self._fric_sos = signal.butter(
            2, [lo, min(hi, 0.45 * fs)], btype="band", fs=fs, output="sos"
        )
        self._fric_zi = np.zeros((self._fric_sos.shape[0], 2))
        self._stick_sos = signal.butter(1, 120.0, btype="low", fs=fs, output="sos")
        self._stick_zi = np.zeros((1, 2))
        self._hum_phase = 0.0
        self._max_delay = max(model.channel_delays)
        self._history = np.zeros(self._max_delay)
        self._pending: list[tuple[float, float, float, float]] = []
        self._prev_force = 0.0
        self._prev_fric = 0.0
        self._prev_hum = 0.0
        self._prev_speed = 0.0
        self._prev_press = 0.0
        self._last_force = 0.0
        self.next_sample_index = 0

    def add_step(
        self, normal_force: float, slip_speed: float, approach_speed: float, joint_speed: float
    ) -> None:
        """One physics step's features: total tool normal force (N), force-weighted slip speed
        (m/s), tool speed along the contact normal before contact (m/s), sum |dq| (rad/s)."""
        m = self.model
        impact = 0.0
        if normal_force >= m.impact_threshold_n and self._prev_force < m.impact_threshold_n:
            impact = m.impact_gain * (abs(approach_speed) + m.impact_floor_mps)
        self._prev_force = normal_force
        rate = (normal_force - self._last_force) * self.model.rate_hz / self.samples_per_step
        self._last_force = normal_force
        press = m.pressure_max * np.tanh(m.pressure_gain * rate / m.pressure_max)
        self._pending.append((normal_force, slip_speed, impact, joint_speed, press))

    @property
    def pending_samples(self) -> int:
        return len(self._pending) * self.samples_per_step

    def render(self) -> np.ndarray:
        """Samples (n, channels) uint16 for all steps added since the last render."""
        m = self.model
        k = len(self._pending)
        n = k * self.samples_per_step
        if k == 0:
            return np.zeros((0, m.channels), dtype=np.uint16)
        feats = np.asarray(self._pending, dtype=np.float64)
        self._pending.clear()
        force, slip, impact, jspeed, press = feats.T
        sps = self.samples_per_step
        # Envelopes: linear ramps between step values (no zipper clicks).
        fric_amp = m.friction_max * np.tanh(m.friction_gain * force * slip / m.friction_max)
        fric_env = self._ramp(fric_amp, self._prev_fric, sps)
        self._prev_fric = float(fric_amp[-1])
        hum_amp = np.minimum(m.hum_gain * jspeed, m.hum_max)
        hum_env = self._ramp(hum_amp, self._prev_hum, sps)
        self._prev_hum = float(hum_amp[-1])
        speed_env = self._ramp(jspeed, self._prev_speed, sps)
        self._prev_speed = float(jspeed[-1])

        # Friction: band-passed noise, modulated by low-passed noise (stick-slip roughness).
        white = self.rng.standard_normal(n)
        band, self._fric_zi = signal.sosfilt(self._fric_sos, white, zi=self._fric_zi)
        rough, self._stick_zi = signal.sosfilt(
            self._stick_sos, self.rng.standard_normal(n), zi=self._stick_zi
        )
        contact = fric_env * band * (1.0 + np.abs(rough))
        contact += self._ramp(press, self._prev_press, sps)
        self._prev_press = float(press[-1])
        # Impacts: impulses (with a little noise burst) into the resonator bank.
        excitation = np.zeros(n)
        hits = np.nonzero(impact)[0]
        for step in hits:
            start = step * sps
            burst = min(48, n - start)
            excitation[start : start + burst] += (
                impact[step] * np.exp(-np.arange(burst) / 8.0) * self.rng.standard_normal(burst)
            )
            excitation[start] += impact[step] * 4.0
        if hits.size or any(np.any(st != 0) for _, _, st in self._modes):
            for mode in self._modes:
                y, mode[2] = signal.lfilter(mode[0], mode[1], excitation, zi=mode[2])
                contact += y
        # Motor hum: three harmonics of a speed-dependent fundamental.
        f0 = m.hum_base_hz + m.hum_slope_hz * speed_env
        phase = self._hum_phase + np.cumsum(2 * np.pi * f0 / m.rate_hz)
        self._hum_phase = float(phase[-1] % (2 * np.pi))
        hum = hum_env * (np.sin(phase) + 0.5 * np.sin(2 * phase) + 0.25 * np.sin(3 * phase))

        # Channels: delayed copies of the contact signal with their own gains, plus hum, noise.
        padded = np.concatenate([self._history, contact])
        if self._max_delay:
            self._history = padded[-self._max_delay :].copy()
        out = np.empty((n, m.channels))
        for c in range(m.channels):
            delay = m.channel_delays[c]
            seg = padded[self._max_delay - delay : self._max_delay - delay + n]
            out[:, c] = m.channel_gains[c] * seg + m.hum_gains[c] * hum
        out += m.noise_std * self.rng.standard_normal(out.shape)
        counts = np.clip(np.rint(m.adc_bias + m.adc_scale * out), 0, 65535).astype(np.uint16)
        self.next_sample_index += n
        return counts

    @staticmethod
    def _ramp(values: np.ndarray, prev: float, sps: int) -> np.ndarray:
        starts = np.concatenate([[prev], values[:-1]])
        frac = (np.arange(1, sps + 1) / sps)[None, :]
        return (starts[:, None] + (values - starts)[:, None] * frac).reshape(-1)


def decode_counts(counts: np.ndarray, model: AudioModel | None = None) -> np.ndarray:
    """ADC counts -> volts, the inverse of the synthesiser's ADC (for analysis and tests)."""
    m = model or AudioModel()
    return (np.asarray(counts, dtype=np.float64) - m.adc_bias) / m.adc_scale


def band_energy(volts: np.ndarray, rate_hz: int, band_hz: tuple[float, float]) -> float:
    """Mean power of the channel-mean signal inside a frequency band (via the FFT)."""
    x = np.asarray(volts, dtype=np.float64)
    if x.ndim == 2:
        x = x.mean(axis=1)
    x = x - x.mean()
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size))) ** 2
    freqs = np.fft.rfftfreq(x.size, 1.0 / rate_hz)
    sel = (freqs >= band_hz[0]) & (freqs < band_hz[1])
    return float(spec[sel].sum() / max(x.size, 1))
