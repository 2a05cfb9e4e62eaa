"""Per-step training samples from episode files.

For control step t of an episode:

* the frame of step t is the latest frame captured at or before the step's time; the model sees
  the frames nearest to that frame's capture time plus each offset (``frame_offsets`` at
  ``frame_rate_hz``: t-45, t-30, t-15, t at 30 Hz), the first frame standing in before the start;
* the audio window ends at that frame's capture time plus the episode's ``mic_latency_s``, mapped
  to a capture-rate sample by the fitted audio clock, and is computed by the shared frontend
  (``ht_service.frontend.spectrogram_batch``: the exact function serving uses) from
  ``EpisodeReader.audio_for_frontend``: recorded gaps hold decoded zeros, as the streaming
  frontend fills them;
* the targets are the next H actions (t .. t+H-1), normalised, with a mask past the episode end.

Spectrograms are computed once per episode (one batch call) and kept in memory; decoded, resized
frames are cached up to ``TrainConfig.frame_cache_bytes``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ht_service.episodes import EpisodeReader, validate_folder
from ht_service.imaging import decode_jpeg, resize_short
from ht_service.policy.config import ModelConfig, TrainConfig
from ht_service.policy.normalization import Normalization

__all__ = [
    "EpisodeData",
    "StepDataset",
    "audio_window_ends",
    "check_adc_calibration",
    "compute_normalization",
    "frame_indices_for_steps",
    "load_episode_data",
    "load_frontend",
    "make_frontend_config",
    "split_episodes",
]

log = logging.getLogger(__name__)


def load_frontend() -> ModuleType:
    """The shared audio frontend (imported lazily: it is built by its own package)."""
    try:
        import ht_service.frontend as frontend
    except ImportError as exc:
        raise RuntimeError(
            "ht_service.frontend is not available (build the Rust extension: "
            f"`pip install -e .`): {exc}"
        ) from exc
    return frontend


@dataclass
class EpisodeData:
    """One episode prepared for sampling."""

    name: str
    path: str
    setting: str
    task: str
    n_steps: int
    frame_idx: np.ndarray  # (T, n_offsets) frame indices per step
    audio_end: np.ndarray  # (T,) exclusive end row of each step's audio window
    actions: np.ndarray  # (T, 6) raw robot-unit actions
    jpegs: list[bytes]
    frames: list[np.ndarray | None] = field(default_factory=list)  # resized uint8 cache
    spec: np.ndarray | None = None  # (T, 1, T_a, F) normalised features
    raw_spec: np.ndarray | None = None  # before normalisation (freed after stats)
    meta: dict[str, Any] = field(default_factory=dict)


def frame_indices_for_steps(
    frame_times: np.ndarray, step_times: np.ndarray, offsets: Sequence[int], rate_hz: float
) -> tuple[np.ndarray, np.ndarray]:
    """(T,) frame of each step and (T, len(offsets)) frame indices for the offsets.

    Offsets are converted to times and matched to the nearest captured frame, so a camera with
    dropped frames or another rate still gets frames from the right moments. This *is*
    :func:`ht_service.runtime.frame_indices`, the function scoring and the streaming server use,
    so training and serving cannot drift apart.
    """
    from ht_service.runtime import frame_indices

    if np.asarray(frame_times).size == 0:
        raise ValueError("episode has no camera frames")
    return frame_indices(frame_times, step_times, offsets, rate_hz)


def check_adc_calibration(path: str | Path, meta: dict[str, Any], frontend_config: Any) -> None:
    """Refuse an episode whose uint16 ADC calibration differs from the frontend config's.

    One frontend config travels in the bundle, so all episodes of a run must decode alike; a
    second rig's episodes decoded with the first rig's bias would train on offset audio.
    """
    if frontend_config is None or meta.get("audio_dtype") != "uint16":
        return
    md = meta.get("metadata") or {}
    for key in ("adc_bias", "adc_scale"):
        if key in md and float(md[key]) != float(getattr(frontend_config, key)):
            raise ValueError(
                f"{path}: metadata {key}={md[key]!r} differs from the run's frontend "
                f"{key}={getattr(frontend_config, key)!r} (taken from the first episode); "
                "train each rig's calibration separately or re-record with one"
            )


def make_frontend_config(
    cfg: ModelConfig, metadata: dict[str, Any] | None = None, frontend: ModuleType | None = None
) -> Any:
    """The frontend preset of ``cfg``, with the episodes' ADC calibration where they carry one."""
    fe = frontend or load_frontend()
    fc = fe.FrontendConfig.preset(cfg.audio_preset)
    md = metadata or {}
    changes = {}
    for key in ("adc_bias", "adc_scale"):
        if key in md and hasattr(fc, key) and getattr(fc, key) != md[key]:
            changes[key] = type(getattr(fc, key))(md[key])
    if changes:
        fc = dataclasses.replace(fc, **changes)
    return fc


def _unnormalized(fc: Any) -> Any:
    """The same frontend without per-bin normalisation (to measure the statistics)."""
    for attr in ("without_normalization",):
        if hasattr(fc, attr):
            return getattr(fc, attr)()
    n = fc.n_bins
    return fc.with_normalization(np.zeros(n), np.ones(n))


def audio_window_ends(reader: EpisodeReader, cur: np.ndarray) -> np.ndarray:
    """(T,) exclusive end rows of the audio windows for current frames ``cur``.

    The window for the frame captured at t ends at ``sample_at_time(t + mic_latency_s)``: an
    event the camera sees at t is in the audio timestamps at t + latency (docs/episodes.md).
    Clipped to the recording.
    """
    lat = float(reader.meta["mic_latency_s"])
    t = reader.frame_times_s[np.asarray(cur, dtype=np.int64)]
    ends = np.array([reader.sample_at_time(float(x) + lat) for x in t], dtype=np.int64)
    return np.clip(ends, 0, reader.n_audio_samples)


def load_episode_data(
    path: str | Path,
    cfg: ModelConfig,
    frontend_config: Any | None,
    frontend: ModuleType | None = None,
) -> EpisodeData:
    """Read one episode: frames (JPEG bytes), indices, actions and raw spectrograms."""
    with EpisodeReader(path) as r:
        if r.n_steps == 0:
            raise ValueError(f"{path}: episode has no control steps")
        if r.n_frames == 0:
            raise ValueError(f"{path}: episode has no camera frames")
        rate = float(r.meta["control_rate_hz"])
        if abs(rate - cfg.control_rate_hz) > 1e-6 * cfg.control_rate_hz:
            # actions are per-step deltas: at another rate the robot would move at another speed
            raise ValueError(
                f"{path}: control_rate_hz {rate} differs from the model's control_rate_hz "
                f"{cfg.control_rate_hz} (the bundle's, which the executor runs at); train with "
                f"ModelConfig(control_rate_hz={rate}) (`ht train --control-rate {rate:g}`)"
            )
        cur, idx = frame_indices_for_steps(
            r.frame_times_s, r.step_times_s, cfg.frame_offsets, cfg.frame_rate_hz
        )
        ends = audio_window_ends(r, cur)
        jpegs = [r.jpeg(i) for i in range(r.n_frames)]
        raw = None
        if cfg.has_audio:
            if frontend_config is None:
                raise ValueError("an audio variant needs a frontend config")
            check_adc_calibration(path, r.meta, frontend_config)
            fe = frontend or load_frontend()
            raw = np.asarray(
                fe.spectrogram_batch(
                    r.audio_for_frontend(frontend_config),
                    r.meta["audio_rate_hz"],
                    _unnormalized(frontend_config),
                    ends,
                ),
                dtype=np.float32,
            )
        return EpisodeData(
            name=Path(path).name,
            path=str(path),
            setting=r.meta["setting"],
            task=r.meta["task"],
            n_steps=r.n_steps,
            frame_idx=idx,
            audio_end=ends,
            actions=r.actions.astype(np.float64),
            jpegs=jpegs,
            frames=[None] * r.n_frames,
            raw_spec=raw,
            meta={"audio_rate_hz": r.meta["audio_rate_hz"], "metadata": r.meta["metadata"]},
        )


def split_episodes(
    names: Sequence[str], val_fraction: float, seed: int, min_val: int = 1
) -> tuple[list[str], list[str]]:
    """Deterministic split by episode (never by step: neighbouring steps are near-duplicates)."""
    names = sorted(names)
    n = len(names)
    if n == 0:
        raise ValueError("no usable episodes")
    if n == 1 or val_fraction <= 0:
        return names, []
    n_val = min(n - 1, max(min_val, round(val_fraction * n)))
    order = np.random.default_rng(seed).permutation(n)
    val = sorted(names[i] for i in order[:n_val])
    train = sorted(names[i] for i in order[n_val:])
    return train, val


def compute_normalization(
    train: Sequence[EpisodeData],
    tcfg: TrainConfig,
    frontend_config: Any | None,
) -> Normalization:
    """Action mean/std over all training steps; per-bin audio mean/std over training windows."""
    acts = np.concatenate([e.actions for e in train], axis=0)
    a_mean = acts.mean(axis=0)
    a_std = acts.std(axis=0)
    floor = np.resize(np.asarray(tcfg.action_std_floor, dtype=np.float64), a_std.shape)
    a_std = np.maximum(a_std, floor)
    audio_mean = audio_std = None
    fdict = None
    if frontend_config is not None and train and train[0].raw_spec is not None:
        n_bins = train[0].raw_spec.shape[-1]
        s1 = np.zeros(n_bins)
        s2 = np.zeros(n_bins)
        count = 0
        for e in train:
            x = e.raw_spec.reshape(-1, n_bins).astype(np.float64)
            s1 += x.sum(axis=0)
            s2 += (x * x).sum(axis=0)
            count += x.shape[0]
        audio_mean = s1 / count
        audio_std = np.sqrt(np.maximum(s2 / count - audio_mean**2, 0.0))
        audio_std = np.maximum(audio_std, tcfg.audio_std_floor)
        fdict = frontend_config.with_normalization(audio_mean, audio_std).to_dict()
    return Normalization(
        action_mean=a_mean,
        action_std=a_std,
        audio_mean=audio_mean,
        audio_std=audio_std,
        frontend=fdict,
        extra={"n_train_episodes": len(train), "n_train_steps": int(acts.shape[0])},
    )


def apply_audio_normalization(
    episodes: Sequence[EpisodeData],
    norm: Normalization,
    frontend_config: Any | None,
    frontend: ModuleType | None = None,
    dtype: Any = np.float32,
) -> None:
    """Normalise each episode's spectrograms the way the frontend does, checked against it.

    The check recomputes a few windows with the normalised frontend config; if they differ (a
    different normalisation formula), every episode is recomputed through the frontend itself, so
    training inputs always equal serving inputs.
    """
    if norm.audio_mean is None or frontend_config is None:
        return
    fe = frontend or load_frontend()
    fc_norm = frontend_config.with_normalization(norm.audio_mean, norm.audio_std)
    mean = np.asarray(fc_norm.norm_mean, dtype=np.float32)
    std = np.asarray(fc_norm.norm_std, dtype=np.float32) + np.float32(
        getattr(fc_norm, "norm_eps", 0.0)
    )
    exact = True
    for i, e in enumerate(episodes):
        if e.raw_spec is None:
            continue
        if i == 0:
            with EpisodeReader(e.path) as r:
                rows = np.arange(0, e.n_steps, max(1, e.n_steps // 4))[:4]
                ref = np.asarray(
                    fe.spectrogram_batch(
                        r.audio_for_frontend(fc_norm),
                        r.meta["audio_rate_hz"],
                        fc_norm,
                        e.audio_end[rows],
                    )
                )
            mine = (e.raw_spec[rows] - mean) / std
            exact = bool(np.allclose(mine, ref, rtol=1e-4, atol=1e-4))
            if not exact:
                log.warning("frontend normalisation differs from (x-mean)/std: recomputing")
        if exact:
            e.spec = ((e.raw_spec - mean) / std).astype(dtype)
        else:
            with EpisodeReader(e.path) as r:
                e.spec = np.asarray(
                    fe.spectrogram_batch(
                        r.audio_for_frontend(fc_norm), r.meta["audio_rate_hz"], fc_norm, e.audio_end
                    ),
                    dtype=dtype,
                )
        e.raw_spec = None


class StepDataset:
    """The (episode, step) samples of some episodes; builds batches (torch imported lazily).

    Steps 0, n, 2n, ... of each episode are samples (n = ``step_stride``, by default
    ``tcfg.step_stride``); every step's action stays in the targets, so a sample's H-step target
    is the same at any stride.
    """

    def __init__(
        self,
        episodes: Sequence[EpisodeData],
        cfg: ModelConfig,
        norm: Normalization,
        tcfg: TrainConfig | None = None,
        *,
        step_stride: int | None = None,
    ) -> None:
        self.episodes = list(episodes)
        self.cfg = cfg
        self.tcfg = tcfg or TrainConfig()
        self.norm = norm
        stride = self.tcfg.step_stride if step_stride is None else step_stride
        if not isinstance(stride, int) or isinstance(stride, bool) or stride <= 0:
            raise ValueError(f"step_stride must be a positive int, got {stride!r}")
        self.step_stride = stride
        h = cfg.horizon
        self.index = np.array(
            [(ei, t) for ei, e in enumerate(self.episodes) for t in range(0, e.n_steps, stride)],
            dtype=np.int64,
        ).reshape(-1, 2)
        self._targets = []
        self._masks = []
        for e in self.episodes:
            a = norm.normalize_actions(e.actions).astype(np.float32)
            pad = np.concatenate([a, np.zeros((h, a.shape[1]), np.float32)])
            m = np.concatenate([np.ones(e.n_steps, np.float32), np.zeros(h, np.float32)])
            self._targets.append(pad)
            self._masks.append(m)
        self._cache_bytes = 0
        self._pool: ThreadPoolExecutor | None = None

    def __len__(self) -> int:
        return int(self.index.shape[0])

    # -- frames ----------------------------------------------------------------------------
    def _frame(self, ei: int, fi: int) -> np.ndarray:
        e = self.episodes[ei]
        img = e.frames[fi]
        if img is None:
            try:
                rgb = decode_jpeg(e.jpegs[fi])
            except ValueError as exc:  # validation decodes only the first and last frames
                raise ValueError(f"{e.path}: frame {fi} does not decode: {exc}") from None
            img = resize_short(rgb, self.cfg.image.resize_short)
            if self._cache_bytes + img.nbytes <= self.tcfg.frame_cache_bytes:
                e.frames[fi] = img
                self._cache_bytes += img.nbytes
        return img

    def _frames_for(self, pairs: np.ndarray) -> list[list[np.ndarray]]:
        need = {
            (int(ei), int(fi))
            for ei, t in pairs
            for fi in self.episodes[ei].frame_idx[t]
            if self.episodes[ei].frames[fi] is None
        }
        if len(need) > 8 and self.tcfg.decode_threads > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.tcfg.decode_threads)
            list(self._pool.map(lambda k: self._frame(*k), sorted(need)))
        return [
            [self._frame(int(ei), int(fi)) for fi in self.episodes[ei].frame_idx[t]]
            for ei, t in pairs
        ]

    # -- batches ---------------------------------------------------------------------------
    def batch(self, rows: np.ndarray, augment: bool = False, generator: Any = None) -> dict:
        """Tensors for samples ``rows`` (indices into ``self.index``).

        images (B, F, 3, S, S) float32 0..255, spec (B, 1, T, F) or None, target (B, H, 6),
        mask (B, H). Augmentation (random crop + colour jitter, one draw per sample shared by
        its frames) uses ``generator`` only, so runs are reproducible and resumable.
        """
        import torch

        from ht_service.policy.augment import color_jitter

        pairs = self.index[np.asarray(rows, dtype=np.int64)]
        crop = self.cfg.image.crop
        frames = self._frames_for(pairs)
        b = len(pairs)
        nf = self.cfg.n_frames_in
        images = torch.empty((b, nf, 3, crop, crop), dtype=torch.uint8)
        jitter_rows = []
        for i, fs in enumerate(frames):
            h, w = fs[0].shape[:2]
            top, left = (h - crop) // 2, (w - crop) // 2
            do_aug = False
            if augment:
                u = torch.rand((), generator=generator).item()
                do_aug = u < self.tcfg.aug_p
                if do_aug:
                    top = int(torch.randint(0, h - crop + 1, (), generator=generator))
                    left = int(torch.randint(0, w - crop + 1, (), generator=generator))
            stack = np.stack([f[top : top + crop, left : left + crop] for f in fs])
            images[i] = torch.from_numpy(np.ascontiguousarray(stack.transpose(0, 3, 1, 2)))
            if do_aug:
                jitter_rows.append(i)
        out_images = images.float()
        for i in jitter_rows:
            out_images[i] = color_jitter(images[i], self.tcfg.color_jitter, generator).float()
        targets = np.stack(
            [self._targets[ei][t : t + self.cfg.horizon] for ei, t in pairs]
        )  # (B, H, 6)
        masks = np.stack([self._masks[ei][t : t + self.cfg.horizon] for ei, t in pairs])
        spec = None
        if self.cfg.has_audio:
            spec = torch.from_numpy(
                np.stack([self.episodes[ei].spec[t] for ei, t in pairs]).astype(np.float32)
            )
        return {
            "images": out_images,
            "spec": spec,
            "target": torch.from_numpy(targets),
            "mask": torch.from_numpy(masks),
            "pairs": pairs,
        }

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def load_folder(
    episodes: str | Path | Sequence[str | Path],
) -> tuple[list[Path], list[str]]:
    """Usable episode paths and the errors of the unusable ones."""
    if isinstance(episodes, (str, Path)) and Path(episodes).is_dir():
        results = validate_folder(episodes)
        good = [Path(r.path) for r in results if r.ok]
        bad = [r.error or r.path for r in results if not r.ok]
        return good, bad
    paths = [Path(p) for p in ([episodes] if isinstance(episodes, (str, Path)) else episodes)]
    return paths, []


def spec_storage_dtype(n_values: int, limit_bytes: int = 2 << 30) -> Any:
    """float32 when the spectrograms fit in ``limit_bytes``, else float16 (halves memory)."""
    return np.float32 if n_values * 4 <= limit_bytes else np.float16


def n_batches(n: int, batch_size: int) -> int:
    return max(1, math.ceil(n / batch_size))
