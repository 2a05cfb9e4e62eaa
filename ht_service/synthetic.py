"""Small synthetic demonstrations where the right action needs both the image and the audio.

No torch and no simulator: numpy + Pillow + h5py, so the service's tests, the default bundle and
the training tests can make episodes in milliseconds.

The scene, seen by a fixed camera: a red marker sits left or right of the start position
(only the image tells which), and the tool descends onto a surface whose height is hidden (the
camera sees neither the height nor, by default, the tool). The expert descends until it
touches the surface, then slides toward the marker while turning. Touching starts an impact
transient followed by friction noise on the 4 contact microphones, so only the audio tells when
to stop descending and start sliding, and only the image tells in which direction. A
vision-only policy cannot know the phase; an audio-only policy cannot know the side.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.episodes import EpisodeWriter
from ht_service.geometry import apply_delta
from ht_service.imaging import encode_jpeg

__all__ = [
    "SETTING_BACKGROUNDS",
    "SyntheticSpec",
    "expert_action",
    "write_synthetic_dataset",
    "write_synthetic_episode",
]

# Visual settings: background colour (the "train"/"test" visual conditions of the paper).
SETTING_BACKGROUNDS: dict[str, tuple[int, int, int]] = {
    "train_a": (70, 110, 70),
    "train_b": (80, 80, 120),
    "test_a": (130, 110, 70),
}


@dataclass(frozen=True)
class SyntheticSpec:
    """Every number of the synthetic task (defaults make ~2 s episodes)."""

    n_steps: int = 60
    control_rate_hz: float = 30.0
    image_height: int = 96
    image_width: int = 128
    jpeg_quality: int = 85
    audio_rate_hz: int = 32000
    audio_channels: int = 4
    audio_dtype: str = "int16"  # or "uint16" (ADC with bias/scale, like the real interface)
    adc_bias: int = 2061
    adc_scale: int = 2400
    audio_block: int = 1067
    audio_preroll_s: float = 0.5  # audio recording starts this long before the first step
    mic_latency_s: float = 0.0  # audio timestamps lag the camera's by this much
    clock_offset_s: float = 100.0  # source clock value at the first step
    first_sample_counter: int = 4096
    timing_jitter_s: float = 0.0005
    step_m: float = 0.005  # descend / slide speed per control step
    turn_rad: float = 0.02  # yaw per step while sliding
    start_z_m: float = 0.30
    surface_z_range_m: tuple[float, float] = (0.21, 0.26)
    noise_floor: float = 0.002  # full-scale units
    friction_level: float = 0.08
    impact_level: float = 0.35
    impact_hz: float = 1500.0
    # draw the tool in the image: off by default, so the phase (descending vs sliding) is only
    # audible; on, the slide becomes visible after its first step
    show_tool: bool = False
    impact_decay_s: float = 0.03
    channel_gains: tuple[float, ...] = (1.0, 0.8, 0.6, 0.9)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def expert_action(marker_side: int, in_contact: bool, spec: SyntheticSpec) -> np.ndarray:
    """The expert's (6,) delta: descend before contact; slide toward the marker and turn after."""
    a = np.zeros(6)
    if in_contact:
        a[0] = marker_side * spec.step_m
        a[5] = marker_side * spec.turn_rad
    else:
        a[2] = -spec.step_m
    return a


def _render(
    rng: np.random.Generator, spec: SyntheticSpec, setting: str, side: int, x_m: float
) -> np.ndarray:
    h, w = spec.image_height, spec.image_width
    bg = np.array(SETTING_BACKGROUNDS.get(setting, (90, 90, 90)), dtype=np.float64)
    img = bg + rng.normal(0.0, 6.0, size=(h, w, 3))
    # marker: a red square a quarter of the width from the side it is on
    mc = w // 2 + side * (w // 4)
    ms = max(4, h // 8)
    r0 = h // 2 - ms
    img[r0 : r0 + 2 * ms, mc - ms : mc + ms] = (220, 30, 30)
    if not spec.show_tool:
        return np.clip(img, 0, 255).astype(np.uint8)
    # tool: a light grey disc at the tool's x (the camera looks down, so height is invisible)
    cx = w / 2 + x_m / 0.2 * (w / 2)
    cy = h / 2 + h / 4
    yy, xx = np.mgrid[0:h, 0:w]
    rad = max(3, h // 12)
    disc = (yy - cy) ** 2 + (xx - cx) ** 2 <= rad**2
    img[disc] = (200, 200, 200)
    return np.clip(img, 0, 255).astype(np.uint8)


def _audio(
    rng: np.random.Generator,
    spec: SyntheticSpec,
    n: int,
    t_audio0: float,
    contact_time: float,
) -> np.ndarray:
    """Full-scale float audio (n, C) on the audio clock (which lags physics by the latency)."""
    rate = spec.audio_rate_hz
    t = t_audio0 + np.arange(n) / rate - spec.mic_latency_s  # physical time of each sample
    x = rng.normal(0.0, spec.noise_floor, size=(n, spec.audio_channels))
    since = t - contact_time
    touching = since >= 0
    friction = rng.normal(0.0, spec.friction_level, size=n)
    # crude band-limiting so friction is not white: a short moving average
    friction = np.convolve(friction, np.ones(3) / math.sqrt(3), mode="same") * touching
    impact = np.where(
        touching,
        spec.impact_level
        * np.exp(-np.clip(since, 0, None) / spec.impact_decay_s)
        * np.sin(2 * np.pi * spec.impact_hz * since),
        0.0,
    )
    gains = np.resize(np.asarray(spec.channel_gains, dtype=np.float64), spec.audio_channels)
    x += (friction + impact)[:, None] * gains[None, :]
    return x


def _quantise(x: np.ndarray, spec: SyntheticSpec) -> np.ndarray:
    if spec.audio_dtype == "int16":
        return np.clip(np.round(x * 32767), -32768, 32767).astype(np.int16)
    if spec.audio_dtype == "uint16":
        return np.clip(np.round(spec.adc_bias + x * spec.adc_scale), 0, 65535).astype(np.uint16)
    if spec.audio_dtype == "int32":
        return np.clip(np.round(x * 2147483647), -(2**31), 2**31 - 1).astype(np.int32)
    if spec.audio_dtype == "float32":
        return x.astype(np.float32)
    raise ValueError(f"audio_dtype {spec.audio_dtype!r} is not supported")


def write_synthetic_episode(
    path: str | Path,
    *,
    seed: int,
    setting: str = "train_a",
    spec: SyntheticSpec | None = None,
    marker_side: int | None = None,
    record_actions: bool = True,
) -> Path:
    """Write one synthetic demonstration to ``path`` (an ``.h5`` file) and return the path."""
    spec = spec or SyntheticSpec()
    rng = np.random.default_rng(seed)
    side = int(marker_side) if marker_side is not None else int(rng.choice([-1, 1]))
    if side not in (-1, 1):
        raise ValueError(f"marker_side must be -1 or 1, got {marker_side!r}")
    surface_z = float(rng.uniform(*spec.surface_z_range_m))
    dt = 1.0 / spec.control_rate_hz
    t0 = spec.clock_offset_s

    # expert rollout on the control clock
    poses = []
    actions = []
    contact_step = None
    pose = np.eye(4)
    pose[:3, 3] = (0.5, 0.0, spec.start_z_m)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool z pointing down, as on a Panda
    for t in range(spec.n_steps):
        in_contact = pose[2, 3] <= surface_z + 1e-9
        if in_contact and contact_step is None:
            contact_step = t
        a = expert_action(side, in_contact, spec)
        nxt = apply_delta(pose, a)
        if a[2] < 0 and nxt[2, 3] < surface_z:  # the surface stops the descent
            nxt[2, 3] = surface_z
            a = a.copy()
            a[2] = surface_z - pose[2, 3]  # record what was executed, so actions match poses
        poses.append(pose)
        actions.append(a)
        pose = nxt
    contact_step = spec.n_steps if contact_step is None else contact_step
    # the tool touches the surface during the step before the first in-contact step
    contact_time = t0 + max(contact_step - 1, 0) * dt + 0.5 * dt
    step_times = t0 + np.arange(spec.n_steps) * dt
    frame_times = step_times - 0.004 + rng.normal(0, spec.timing_jitter_s, spec.n_steps)
    frame_times = np.maximum.accumulate(frame_times)

    # audio on its own clock, starting before the first step
    rate = spec.audio_rate_hz
    t_audio0 = t0 - spec.audio_preroll_s
    n_audio = math.ceil((spec.audio_preroll_s + spec.n_steps * dt + 0.1) * rate)
    audio = _quantise(_audio(rng, spec, n_audio, t_audio0, contact_time), spec)

    metadata = {
        "synthetic": True,
        "seed": int(seed),
        "marker_side": side,
        "surface_z_m": surface_z,
        "contact_step": int(contact_step),
        "adc_bias": spec.adc_bias,
        "adc_scale": spec.adc_scale,
        "spec": spec.to_dict(),
    }
    with EpisodeWriter(
        path,
        task="synthetic_touch",
        setting=setting,
        audio_rate_hz=rate,
        audio_channels=spec.audio_channels,
        audio_dtype=spec.audio_dtype,
        camera_rate_hz=spec.control_rate_hz,
        control_rate_hz=spec.control_rate_hz,
        mic_latency_s=spec.mic_latency_s,
        metadata=metadata,
    ) as w:
        for b0 in range(0, n_audio, spec.audio_block):
            block = audio[b0 : b0 + spec.audio_block]
            jitter = float(rng.normal(0, spec.timing_jitter_s))
            w.add_audio(block, spec.first_sample_counter + b0, t_audio0 + b0 / rate + jitter)
        for i in range(spec.n_steps):
            x_m = float(poses[i][0, 3] - 0.5)
            rgb = _render(rng, spec, setting, side, x_m)
            w.add_frame(encode_jpeg(rgb, quality=spec.jpeg_quality), float(frame_times[i]))
            w.add_step(
                float(step_times[i]), poses[i], actions[i] if record_actions else None, q=None
            )
        return w.finish(success=True, reward=1.0)


def write_synthetic_dataset(
    folder: str | Path,
    n_episodes: int,
    *,
    seed: int = 0,
    settings: tuple[str, ...] = ("train_a", "train_b"),
    spec: SyntheticSpec | None = None,
    **overrides: Any,
) -> list[Path]:
    """Write ``n_episodes`` episodes named ``ep_0000.h5``...; marker sides alternate.

    ``overrides`` replace fields of ``spec`` (e.g. ``n_steps=40``).
    """
    if int(n_episodes) <= 0:
        raise ValueError(f"n_episodes must be positive, got {n_episodes!r}")
    spec = replace(spec or SyntheticSpec(), **overrides)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(int(n_episodes)):
        paths.append(
            write_synthetic_episode(
                out / f"ep_{i:04d}.h5",
                seed=seed * 100003 + i,
                setting=settings[i % len(settings)],
                spec=spec,
                marker_side=1 if (i // len(settings)) % 2 == 0 else -1,
            )
        )
    return paths
