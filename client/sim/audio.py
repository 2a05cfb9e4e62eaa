"""Contact audio synthesised from the simulator's contact forces and slip speeds.

What a piezo contact microphone on a gripper hears, reduced to the parts a policy can use:

* impact transients: when the tool's normal force rises from (near) zero, an impulse whose size
  grows with the approach speed excites a bank of decaying resonances (the tool's modes);
* friction noise: band-passed noise with amplitude proportional to normal force x slip speed,
  roughened by a random stick-slip modulation;
* motor hum: harmonics of a fundamental that rises with the joint speeds, amplitude proportional
  to the summed joint speed (heard even in free motion, so silence is not the only "no contact"
  cue);
* sensor noise: independent white noise per channel;
* what a real contact microphone also records (`AudioModel.for_episode`): per-episode channel
  gains, tool-mode and microphone resonances and noise floor; ambient room noise and mains hum;
  knocks that the task does not cause (a Poisson process, through the table's modes, arriving
  at the microphones with their own gains and delays); motor noise driven by the *commanded*
  joint speed with random pitch wobble and amplitude flutter; and a small offset, drift and
  jitter of the audio clock against the camera's. The train and test settings use different
  ambient "recordings" (spectrum, level, mains frequency) and knock rates.

Four channels see the same mechanical source with their own gains and small delays (different
mounting points), then a biased ADC turns volts into uint16 counts: ``u = bias + scale * x``
(defaults 2061 and 2400, which `ht_service.frontend` decodes as ``(u - bias) / scale``).

The synthesiser is fed one record per physics step and renders lazily, in batches, so the cost
is a few filter calls per control tick rather than per physics step.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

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
    # Scale of every contact term (impacts, friction, piezo strain): 1 for real episodes, 0 for
    # the evidence run's "no contact" audio control (hum, ambient, knocks and noise unchanged,
    # every random stream drawn as usual).
    contact_scale: float = 1.0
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
    # ---- realism. `for_episode` draws the per-episode values from the seed; with
    # randomize=False it returns the model unchanged (the clean model of the fields above).
    randomize: bool = True
    gain_spread: float = 0.3  # channel gains x U(1 - s, 1 + s)
    mode_spread: float = 0.08  # tool-mode frequencies x U(1 - s, 1 + s)
    decay_scale_range: tuple[float, float] = (0.75, 1.35)  # tool-mode decay times x U(...)
    noise_scale_range: tuple[float, float] = (0.6, 1.8)  # sensor noise floor x U(...)
    # Microphone resonance per channel (mounting): a peak added to the channel's signal.
    mic_resonance_hz: tuple[float, ...] = ()  # per channel; () = none
    mic_resonance_gain: tuple[float, ...] = ()
    mic_resonance_range_hz: tuple[float, float] = (2200.0, 6500.0)
    mic_resonance_gain_range: tuple[float, float] = (0.3, 1.5)
    # Ambient sound (not caused by the task): band-limited noise plus mains hum.
    ambient_std: float = 0.0
    ambient_band_hz: tuple[float, float] = (40.0, 400.0)
    mains_hz: float = 50.0
    mains_v: float = 0.0
    # Knocks not caused by the task: Poisson times, impulses through the table's modes.
    knock_rate_hz: float = 0.0
    knock_amp_range: tuple[float, float] = (1.0, 3.0)  # impulse size, V
    knock_mode_hz: tuple[float, ...] = (520.0, 1350.0, 3100.0)
    knock_decay_s: tuple[float, ...] = (0.012, 0.007, 0.004)
    knock_gains: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    knock_delays: tuple[int, ...] = (0, 0, 0, 0)
    extra_knocks_s: tuple[float, ...] = ()  # deterministic knocks (tests, analysis)
    # Motor noise from the commanded joint speed: pitch wobble (relative), amplitude flutter,
    # broadband servo/gear noise (V per rad/s of commanded speed).
    motor_wobble: float = 0.0
    motor_flutter: float = 0.0
    motor_noise_gain: float = 0.0
    # Audio clock against the camera's: capture time = offset + index / rate x (1 + drift)
    # + per-block jitter (s, ppm, s std).
    clock_offset_s: float = 0.0
    clock_drift_ppm: float = 0.0
    clock_jitter_s: float = 0.0

    def for_episode(self, seed: int, setting: str = "train") -> AudioModel:
        """The concrete model of one episode: per-episode gains, resonances, noise floor,
        knock and clock parameters drawn from `seed` (their own stream, so the physics and
        the rest of the audio do not change), the ambient of `setting` ("train": a quiet room,
        low rumble and 50 Hz mains, 0.3 knocks/s; "test": a workshop, louder and brighter
        ambient, 60 Hz mains, 0.6 knocks/s, gains drawn around 0.85). Returns self unchanged
        when `randomize` is False."""
        if not self.randomize:
            return self
        rng = np.random.default_rng([int(seed), 11])
        u = rng.uniform
        n = self.channels
        test = setting == "test"
        level = 0.85 if test else 1.0
        lo, hi = self.mic_resonance_range_hz
        glo, ghi = self.mic_resonance_gain_range
        return replace(
            self,
            randomize=False,
            channel_gains=tuple(
                float(g * level * u(1 - self.gain_spread, 1 + self.gain_spread))
                for g in self.channel_gains
            ),
            hum_gains=tuple(float(g * u(0.6, 1.4)) for g in self.hum_gains),
            mode_hz=tuple(
                float(f * u(1 - self.mode_spread, 1 + self.mode_spread)) for f in self.mode_hz
            ),
            mode_decay_s=tuple(float(t * u(*self.decay_scale_range)) for t in self.mode_decay_s),
            noise_std=float(self.noise_std * u(*self.noise_scale_range)),
            mic_resonance_hz=tuple(float(u(lo, hi)) for _ in range(n)),
            mic_resonance_gain=tuple(float(u(glo, ghi)) for _ in range(n)),
            ambient_std=float(u(0.0015, 0.003) if test else u(0.0008, 0.0015)),
            ambient_band_hz=(300.0, 3000.0) if test else (40.0, 400.0),
            mains_hz=60.0 if test else 50.0,
            mains_v=float(u(0.001, 0.003) if test else u(0.0005, 0.0015)),
            knock_rate_hz=0.6 if test else 0.3,
            knock_mode_hz=tuple(float(f * u(0.8, 1.25)) for f in self.knock_mode_hz),
            knock_gains=tuple(float(u(0.4, 1.2)) for _ in range(n)),
            knock_delays=tuple(int(rng.integers(10, 40)) for _ in range(n)),
            hum_base_hz=float(u(85.0, 140.0)),
            hum_slope_hz=float(u(35.0, 85.0)),
            hum_gain=float(self.hum_gain * u(0.6, 1.5)),
            motor_wobble=float(u(0.02, 0.06)),
            motor_flutter=float(u(0.2, 0.5)),
            motor_noise_gain=float(u(0.0005, 0.0015)),
            clock_offset_s=float(u(0.0, 0.004)),
            clock_drift_ppm=float(u(-80.0, 80.0)),
            clock_jitter_s=0.0001,
        )

    def __post_init__(self) -> None:
        n = self.channels
        for name in ("channel_gains", "channel_delays", "hum_gains", "knock_gains", "knock_delays"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} must have {n} entries, got {getattr(self, name)}")
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        if len(self.mode_hz) != len(self.mode_decay_s):
            raise ValueError("mode_hz and mode_decay_s must have the same length")
        if len(self.knock_mode_hz) != len(self.knock_decay_s):
            raise ValueError("knock_mode_hz and knock_decay_s must have the same length")
        if len(self.mic_resonance_hz) not in (0, n) or len(self.mic_resonance_gain) != len(
            self.mic_resonance_hz
        ):
            raise ValueError(f"mic_resonance_hz / _gain must both have 0 or {n} entries")


def _resonators(freqs, decays, fs) -> list:
    """Two-pole resonators (b, a, state), unit-ish peak gain."""
    bank = []
    for f, tau in zip(freqs, decays, strict=True):
        r = np.exp(-1.0 / (tau * fs))
        w = 2 * np.pi * min(f, 0.45 * fs) / fs
        bank.append([np.array([1.0 - r]), np.array([1.0, -2 * r * np.cos(w), r * r]), np.zeros(2)])
    return bank


class _Delays:
    """Per-channel delayed copies of a mono signal, continuous across calls."""

    def __init__(self, delays) -> None:
        self.delays = tuple(int(d) for d in delays)
        self.max = max(self.delays) if self.delays else 0
        self.history = np.zeros(self.max)

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        n = x.size
        padded = np.concatenate([self.history, x])
        if self.max:
            self.history = padded[-self.max :].copy()
        return [padded[self.max - d : self.max - d + n] for d in self.delays]


class ContactAudioSynth:
    """Turns per-physics-step contact features into 4-channel uint16 capture samples.

    `add_step` records one physics step (`samples_per_step` samples); `render` turns everything
    recorded so far into samples. Filter and oscillator states carry across calls, so the
    output is one continuous signal however it is batched. `knock_times_s` lists the knocks
    (not caused by the task) of the whole run, for analysis and tests."""

    KNOCK_HORIZON_S = 600.0

    def __init__(self, model: AudioModel, samples_per_step: int, seed: int = 0) -> None:
        if samples_per_step <= 0:
            raise ValueError(f"samples_per_step must be positive, got {samples_per_step}")
        self.model = model
        self.samples_per_step = int(samples_per_step)
        self.rng = np.random.default_rng(seed)
        # The realism parts draw from their own stream, so they do not shift the others.
        self._rng2 = np.random.default_rng([int(seed), 12])
        fs = model.rate_hz
        self._modes = _resonators(model.mode_hz, model.mode_decay_s, fs)
        lo, hi = model.friction_band_hz
        self._fric_sos = signal.butter(
            2, [lo, min(hi, 0.45 * fs)], btype="band", fs=fs, output="sos"
        )
        self._fric_zi = np.zeros((self._fric_sos.shape[0], 2))
        self._stick_sos = signal.butter(1, 120.0, btype="low", fs=fs, output="sos")
        self._stick_zi = np.zeros((1, 2))
        self._hum_phase = 0.0
        self._contact_delays = _Delays(model.channel_delays)
        self._pending: list[tuple[float, ...]] = []
        self._prev_force = 0.0
        self._prev_fric = 0.0
        self._prev_hum = 0.0
        self._prev_speed = 0.0
        self._prev_press = 0.0
        self._prev_motor = 0.0
        self._last_force = 0.0
        self.next_sample_index = 0
        # Ambient: band-limited noise normalised to ambient_std, plus mains hum.
        alo, ahi = model.ambient_band_hz
        self._amb_sos = signal.butter(
            2, [alo, min(ahi, 0.45 * fs)], btype="band", fs=fs, output="sos"
        )
        self._amb_zi = np.zeros((self._amb_sos.shape[0], 2))
        self._amb_scale = 1.0 / np.sqrt(max(2.0 * (ahi - alo) / fs, 1e-6))
        self._mains_phase = 0.0
        # Motor: servo/gear noise band, pitch wobble and amplitude flutter (AR(1) per step, 0.2 s).
        self._motor_sos = signal.butter(
            2, [1500.0, min(6000.0, 0.45 * fs)], btype="band", fs=fs, output="sos"
        )
        self._motor_zi = np.zeros((self._motor_sos.shape[0], 2))
        self._motor_scale = 1.0 / np.sqrt(2.0 * 4500.0 / fs)
        self._ar = np.exp(-self.samples_per_step / fs / 0.2)
        self._wobble = 0.0
        self._flutter = 0.0
        self._prev_wobble = 0.0
        self._prev_flutter = 0.0
        # Knocks: Poisson times over the horizon plus the model's deterministic ones.
        times = list(model.extra_knocks_s)
        if model.knock_rate_hz > 0:
            t = 0.0
            krng = np.random.default_rng([int(seed), 13])
            while True:
                t += float(krng.exponential(1.0 / model.knock_rate_hz))
                if t > self.KNOCK_HORIZON_S:
                    break
                times.append(t)
        self.knock_times_s = sorted(float(t) for t in times)
        krng = np.random.default_rng([int(seed), 14])
        self._knock_amps = [float(krng.uniform(*model.knock_amp_range)) for _ in self.knock_times_s]
        self._knock_samples = np.array([round(t * fs) for t in self.knock_times_s], dtype=np.int64)
        self._knocks = _resonators(model.knock_mode_hz, model.knock_decay_s, fs)
        self._knock_delays = _Delays(model.knock_delays)
        self._knock_carry = np.zeros(0)
        # Microphone resonances: a peak added per channel.
        self._mic = []
        for f, g in zip(model.mic_resonance_hz, model.mic_resonance_gain, strict=True):
            b, a = signal.iirpeak(min(f, 0.45 * fs), 4.0, fs=fs)
            self._mic.append([b, a, np.zeros(2), g])

    def capture_time(self, first_sample_index: int) -> float:
        """Audio-clock capture time of a block starting at `first_sample_index`: offset, drift
        and a small per-block jitter against the simulated (camera) clock."""
        m = self.model
        t = m.clock_offset_s + first_sample_index / m.rate_hz * (1.0 + 1e-6 * m.clock_drift_ppm)
        if m.clock_jitter_s > 0:
            t += float(
                np.clip(
                    self._rng2.normal(0.0, m.clock_jitter_s),
                    -3 * m.clock_jitter_s,
                    3 * m.clock_jitter_s,
                )
            )
        return max(t, 0.0)

    def add_step(
        self,
        normal_force: float,
        slip_speed: float,
        approach_speed: float,
        joint_speed: float,
        commanded_speed: float | None = None,
    ) -> None:
        """One physics step's features: total tool normal force (N), force-weighted slip speed
        (m/s), tool speed along the contact normal before contact (m/s), sum |dq| (rad/s), and
        the commanded joint speed sum |dq_d| (rad/s) that drives the motor noise (default: the
        joint speed)."""
        m = self.model
        impact = 0.0
        if normal_force >= m.impact_threshold_n and self._prev_force < m.impact_threshold_n:
            impact = m.impact_gain * (abs(approach_speed) + m.impact_floor_mps)
        self._prev_force = normal_force
        rate = (normal_force - self._last_force) * self.model.rate_hz / self.samples_per_step
        self._last_force = normal_force
        press = m.pressure_max * np.tanh(m.pressure_gain * rate / m.pressure_max)
        cmd = joint_speed if commanded_speed is None else commanded_speed
        a = self._ar
        self._wobble = a * self._wobble + np.sqrt(1 - a * a) * self._rng2.standard_normal()
        self._flutter = a * self._flutter + np.sqrt(1 - a * a) * self._rng2.standard_normal()
        self._pending.append(
            (normal_force, slip_speed, impact, cmd, press, self._wobble, self._flutter)
        )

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
        force, slip, impact, jspeed, press, wobble, flutter = feats.T
        sps = self.samples_per_step
        s0 = self.next_sample_index
        # Envelopes: linear ramps between step values (no zipper clicks).
        fric_amp = m.friction_max * np.tanh(m.friction_gain * force * slip / m.friction_max)
        fric_env = self._ramp(fric_amp, self._prev_fric, sps)
        self._prev_fric = float(fric_amp[-1])
        hum_amp = np.minimum(m.hum_gain * jspeed, m.hum_max)
        hum_env = self._ramp(hum_amp, self._prev_hum, sps)
        self._prev_hum = float(hum_amp[-1])
        speed_env = self._ramp(jspeed, self._prev_speed, sps)
        self._prev_speed = float(jspeed[-1])
        wob_env = self._ramp(wobble, self._prev_wobble, sps)
        self._prev_wobble = float(wobble[-1])
        flut_env = self._ramp(flutter, self._prev_flutter, sps)
        self._prev_flutter = float(flutter[-1])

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
        # Motor hum: three harmonics of a fundamental that follows the commanded joint speed,
        # with a slow random pitch wobble and amplitude flutter (a servo is not a tone
        # generator), plus broadband servo/gear noise.
        f0 = (m.hum_base_hz + m.hum_slope_hz * speed_env) * (1.0 + m.motor_wobble * wob_env)
        phase = self._hum_phase + np.cumsum(2 * np.pi * f0 / m.rate_hz)
        self._hum_phase = float(phase[-1] % (2 * np.pi))
        amp = hum_env * np.maximum(1.0 + m.motor_flutter * flut_env, 0.0)
        hum = amp * (np.sin(phase) + 0.5 * np.sin(2 * phase) + 0.25 * np.sin(3 * phase))
        if m.motor_noise_gain > 0:
            mn, self._motor_zi = signal.sosfilt(
                self._motor_sos, self._rng2.standard_normal(n), zi=self._motor_zi
            )
            hum = (
                hum
                + m.motor_noise_gain
                * self._motor_scale
                * speed_env
                * np.maximum(1.0 + m.motor_flutter * flut_env, 0.0)
                * mn
            )
        # Ambient (shared by all channels: the room) and mains pickup.
        ambient = np.zeros(n)
        if m.ambient_std > 0:
            amb, self._amb_zi = signal.sosfilt(
                self._amb_sos, self._rng2.standard_normal(n), zi=self._amb_zi
            )
            ambient += m.ambient_std * self._amb_scale * amb
        if m.mains_v > 0:
            ph = self._mains_phase + 2 * np.pi * m.mains_hz / m.rate_hz * np.arange(1, n + 1)
            self._mains_phase = float(ph[-1] % (2 * np.pi))
            ambient += m.mains_v * (np.sin(ph) + 0.3 * np.sin(3 * ph))
        # Knocks not caused by the task, through the table's modes.
        knock = self._render_knocks(s0, n)

        # Channels: delayed copies of the contact signal and the knocks with their own gains,
        # the microphone's resonance, plus hum, ambient and noise.
        contact_ch = self._contact_delays(contact * m.contact_scale)
        knock_ch = self._knock_delays(knock) if knock is not None else None
        out = np.empty((n, m.channels))
        for c in range(m.channels):
            x = m.channel_gains[c] * contact_ch[c]
            if knock_ch is not None:
                x = x + m.knock_gains[c] * knock_ch[c]
            x = x + m.hum_gains[c] * hum + ambient
            if self._mic:
                b, a, zi, g = self._mic[c]
                y, self._mic[c][2] = signal.lfilter(b, a, x, zi=zi)
                x = x + g * y
            out[:, c] = x
        out += m.noise_std * self.rng.standard_normal(out.shape)
        counts = np.clip(np.rint(m.adc_bias + m.adc_scale * out), 0, 65535).astype(np.uint16)
        self.next_sample_index += n
        return counts

    def _render_knocks(self, s0: int, n: int) -> np.ndarray | None:
        sel = np.nonzero((self._knock_samples >= s0) & (self._knock_samples < s0 + n))[0]
        ringing = any(np.any(st != 0) for _, _, st in self._knocks)
        if not sel.size and not ringing:
            return None
        excitation = np.zeros(n)
        for i in sel:
            start = int(self._knock_samples[i] - s0)
            burst = min(64, n - start)
            amp = self._knock_amps[i]
            excitation[start : start + burst] += (
                amp * np.exp(-np.arange(burst) / 10.0) * self._rng2.standard_normal(burst)
            )
            excitation[start] += amp * 4.0
        out = np.zeros(n)
        for mode in self._knocks:
            y, mode[2] = signal.lfilter(mode[0], mode[1], excitation, zi=mode[2])
            out += y
        if not sel.size and np.max(np.abs(out)) < 1e-7:  # rung out: stop filtering
            for mode in self._knocks:
                mode[2][:] = 0.0
        return out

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
