"""The audio frontend: capture blocks -> model-rate mono -> spectrogram, one definition for
training, batch scoring and the streaming server.

The numerics live in Rust (`rust/dsp`, exposed as `ht_service._native`); this module holds the
configuration, the argument checks and the Python API. It imports numpy only (no torch,
fastapi or onnxruntime), because the robot side uses it too.

Definitions (docs/frontend.md has the long form):

* The capture stream is decoded, averaged over the used channels and resampled to the model
  rate with torchaudio's windowed-sinc filter, carrying state across blocks. After ``n``
  capture samples, the model-rate samples that exist are those whose filter support lies
  entirely before ``n`` (a delay of ``width + orig`` capture samples at most).
* "The window ending at sample n": for frames on the absolute grid (``center=False``, the
  default ``paper16k``), frame ``f`` covers model samples ``[f*hop, f*hop + n_fft)`` and the
  window is the ``n_frames`` most recent complete frames; samples before the stream start are
  zeros. For centred configs (``avid24k``) it is the last ``window_samples`` model samples,
  padded and framed the way AVID (librosa) does, keeping the first ``n_frames`` frames.
* dB with ``top_db`` clamps at ``max - top_db`` over the whole (T x F) window, then per-bin
  normalisation ``(x - mean) / (std + norm_eps)``. Output is float32 (1, T, F), time first.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache, lru_cache
from importlib import resources
from typing import Any, NamedTuple

import numpy as np

from ht_service import _native

__all__ = [
    "DTYPES",
    "PRESETS",
    "AudioWindow",
    "FrontendConfig",
    "Resampler",
    "StreamingFrontend",
    "avid_norm_stats",
    "model_samples_complete",
    "resample",
    "spectrogram",
    "spectrogram_batch",
]

#: Capture dtypes the frontend decodes.
DTYPES = ("int16", "uint16", "int32", "float32")
#: Named presets, each documented in docs/frontend.md.
PRESETS = ("paper16k", "avid24k", "byola16k")
CONFIG_VERSION = 1
_FLOAT32_EPS = float(np.finfo(np.float32).eps)


@lru_cache(maxsize=1)
def avid_norm_stats() -> tuple[tuple[float, ...], tuple[float, ...]]:
    """AVID's published AudioSet per-bin dB statistics (257 means, 257 stds).

    Source: github.com/facebookresearch/AVID-CMA, datasets/assets/
    audio-spectDB-24k-513-norm-stats.npz (257 values per vector despite the name), shipped as
    ht_service/data/avid_audioset_24k_norm_stats.json.
    """
    text = (
        resources.files("ht_service")
        .joinpath("data/avid_audioset_24k_norm_stats.json")
        .read_text(encoding="utf-8")
    )
    d = json.loads(text)
    return tuple(float(x) for x in d["mean"]), tuple(float(x) for x in d["std"])


@dataclass(frozen=True)
class FrontendConfig:
    """Everything that defines the audio features; travels inside model bundles.

    Build one with `FrontendConfig.preset(name)`; round-trip with `to_dict` / `from_dict`.
    Construction validates the config (ValueError/TypeError naming the field and value).
    """

    name: str = "paper16k"
    model_rate_hz: int = 16000
    n_fft: int = 1024
    win_length: int = 1024
    hop_length: int = 160
    n_frames: int = 200
    center: bool = False
    pad_mode: str = "reflect"
    window_samples: int | None = None
    filterbank: str = "mel"
    n_mels: int = 128
    f_min: float = 0.0
    f_max: float | None = 8000.0
    mel_scale: str = "htk"
    mel_norm: str | None = None
    compression: str = "db"
    amin: float = 1e-10
    ref: float = 1.0
    top_db: float | None = 100.0
    log_eps: float = _FLOAT32_EPS
    norm_mean: tuple[float, ...] | None = None
    norm_std: tuple[float, ...] | None = None
    norm_eps: float = 0.0
    adc_bias: float = 2061.0
    adc_scale: float = 2400.0
    lowpass_filter_width: int = 6
    rolloff: float = 0.99
    _compiled: Any = field(default=None, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "_compiled":
                continue
            value = getattr(self, f.name)
            object.__setattr__(self, f.name, _check_field(f.name, value))
        object.__setattr__(self, "_compiled", _compile(self))

    # -- presets ---------------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str = "paper16k") -> FrontendConfig:
        """A named, documented config: 'paper16k' (default), 'avid24k' or 'byola16k'.

        Presets are immutable and cached, so repeated calls share the compiled native part.
        """
        if cls is FrontendConfig and isinstance(name, str) and name in PRESETS:
            return _cached_preset(name)
        return cls._build_preset(name)

    @classmethod
    def _build_preset(cls, name: str) -> FrontendConfig:
        if name == "paper16k":
            return cls()
        if name == "avid24k":
            mean, std = avid_norm_stats()
            return cls(
                name="avid24k",
                model_rate_hz=24000,
                n_fft=1024,
                win_length=1024,
                hop_length=240,
                n_frames=200,
                center=True,
                pad_mode="reflect",
                window_samples=48000,
                filterbank="avid_pairs",
                n_mels=257,
                f_min=0.0,
                f_max=None,
                compression="db",
                amin=1e-10,
                ref=1.0,
                top_db=100.0,
                norm_mean=mean,
                norm_std=std,
                norm_eps=1e-5,
            )
        if name == "byola16k":
            return cls(
                name="byola16k",
                model_rate_hz=16000,
                n_fft=1024,
                win_length=1024,
                hop_length=160,
                n_frames=200,
                n_mels=64,
                f_min=60.0,
                f_max=7800.0,
                mel_scale="htk",
                compression="ln",
                log_eps=_FLOAT32_EPS,
                top_db=None,
            )
        raise ValueError(f"preset name={name!r}: must be one of {', '.join(PRESETS)}")

    # -- derived ---------------------------------------------------------------------------
    @property
    def n_bins(self) -> int:
        """Feature bins per frame (F)."""
        return int(self._compiled.n_bins)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape of one window: (1, T, F)."""
        return (1, self.n_frames, self.n_bins)

    @property
    def span_samples(self) -> int:
        """Model-rate samples one window covers."""
        return int(self._compiled.span_samples)

    def span_seconds(self) -> float:
        return self.span_samples / self.model_rate_hz

    def with_normalization(
        self,
        mean: Sequence[float] | np.ndarray,
        std: Sequence[float] | np.ndarray,
        eps: float | None = None,
    ) -> FrontendConfig:
        """The same config with per-bin statistics (from training): (x - mean) / (std + eps)."""
        m = np.asarray(mean, dtype=np.float64).ravel()
        s = np.asarray(std, dtype=np.float64).ravel()
        if m.shape != (self.n_bins,) or s.shape != (self.n_bins,):
            raise ValueError(
                f"normalization: mean has {m.size} and std {s.size} values, expected "
                f"{self.n_bins} each (one per bin)"
            )
        changes: dict[str, Any] = {
            "norm_mean": tuple(float(np.float32(x)) for x in m),
            "norm_std": tuple(float(np.float32(x)) for x in s),
        }
        if eps is not None:
            changes["norm_eps"] = eps
        return dataclasses.replace(self, **changes)

    def without_normalization(self) -> FrontendConfig:
        return dataclasses.replace(self, norm_mean=None, norm_std=None)

    # -- serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict; `from_dict(to_dict())` gives an equal config."""
        d: dict[str, Any] = {"version": CONFIG_VERSION}
        for f in dataclasses.fields(self):
            if f.name == "_compiled":
                continue
            v = getattr(self, f.name)
            d[f.name] = list(v) if isinstance(v, tuple) else v
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FrontendConfig:
        if not isinstance(d, dict):
            raise TypeError(f"frontend config: expected a dict, got {type(d).__name__}")
        d = dict(d)
        version = d.pop("version", CONFIG_VERSION)
        if version != CONFIG_VERSION:
            raise ValueError(f"frontend config version={version!r}: this code reads version 1")
        names = {f.name for f in dataclasses.fields(cls) if f.name != "_compiled"}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"frontend config: unknown keys {unknown}")
        for k in ("norm_mean", "norm_std"):
            if d.get(k) is not None:
                if not isinstance(d[k], (list, tuple)):
                    raise TypeError(f"{k}: expected a list of floats, got {type(d[k]).__name__}")
                d[k] = tuple(d[k])
        return cls(**d)

    def __reduce__(self) -> tuple[Any, tuple[dict[str, Any]]]:
        # The compiled native part is rebuilt from the fields (pickling for worker processes).
        return (FrontendConfig.from_dict, (self.to_dict(),))

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, text: str) -> FrontendConfig:
        return cls.from_dict(json.loads(text))


@cache
def _cached_preset(name: str) -> FrontendConfig:
    return FrontendConfig._build_preset(name)


_INT_FIELDS = (
    "model_rate_hz",
    "n_fft",
    "win_length",
    "hop_length",
    "n_frames",
    "n_mels",
    "lowpass_filter_width",
)
_FLOAT_FIELDS = ("f_min", "amin", "ref", "log_eps", "norm_eps", "adc_bias", "adc_scale", "rolloff")
_STR_CHOICES = {
    "pad_mode": ("reflect", "constant"),
    "filterbank": ("mel", "avid_pairs"),
    "mel_scale": ("htk", "slaney"),
    "compression": ("db", "ln"),
}


def _check_field(name: str, value: Any) -> Any:
    """Type-checks one field and normalises it (ints stay ints, floats become float)."""
    if name in _INT_FIELDS or (name == "window_samples" and value is not None):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise TypeError(f"{name}={value!r}: expected an int")
        return int(value)
    if name in _FLOAT_FIELDS or (name in ("f_max", "top_db") and value is not None):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise TypeError(f"{name}={value!r}: expected a number")
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"{name}={value!r}: must be finite")
        return v
    if name in _STR_CHOICES:
        if value not in _STR_CHOICES[name]:
            raise ValueError(f"{name}={value!r}: must be one of {_STR_CHOICES[name]}")
        return value
    if name == "mel_norm":
        if value not in (None, "slaney"):
            raise ValueError(f"mel_norm={value!r}: must be None or 'slaney'")
        return value
    if name == "center":
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"center={value!r}: expected a bool")
        return bool(value)
    if name == "name":
        if not isinstance(value, str):
            raise TypeError(f"name={value!r}: expected a str")
        return value
    if name in ("norm_mean", "norm_std"):
        if value is None:
            return None
        if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
            raise TypeError(f"{name}: expected a sequence of floats, got {type(value).__name__}")
        out = []
        for x in value:
            if isinstance(x, bool) or not isinstance(x, numbers.Real):
                raise TypeError(f"{name}: expected floats, got {x!r}")
            out.append(float(x))
        return tuple(out)
    return value


def _compile(cfg: FrontendConfig) -> Any:
    if cfg.center and cfg.window_samples is None:
        raise ValueError("window_samples=None: a centred config needs the window length")
    f_max = cfg.model_rate_hz / 2 if cfg.f_max is None else cfg.f_max
    return _native.NativeConfig(
        model_rate_hz=cfg.model_rate_hz,
        n_fft=cfg.n_fft,
        win_length=cfg.win_length,
        hop_length=cfg.hop_length,
        n_frames=cfg.n_frames,
        center=cfg.center,
        pad_mode=cfg.pad_mode,
        window_samples=cfg.window_samples or 0,
        filterbank=cfg.filterbank,
        n_mels=cfg.n_mels,
        f_min=cfg.f_min,
        f_max=f_max,
        mel_scale=cfg.mel_scale,
        mel_norm=cfg.mel_norm,
        compression=cfg.compression,
        amin=cfg.amin,
        reference=cfg.ref,
        top_db=cfg.top_db,
        log_eps=cfg.log_eps,
        norm_mean=None if cfg.norm_mean is None else list(cfg.norm_mean),
        norm_std=None if cfg.norm_std is None else list(cfg.norm_std),
        norm_eps=cfg.norm_eps,
        adc_bias=cfg.adc_bias,
        adc_scale=cfg.adc_scale,
        lowpass_filter_width=cfg.lowpass_filter_width,
        rolloff=cfg.rolloff,
    )


# -- argument checks ---------------------------------------------------------------------------


def _check_rate(rate: Any) -> int:
    if isinstance(rate, bool) or not isinstance(rate, numbers.Integral):
        if isinstance(rate, float) and rate.is_integer() and rate > 0:
            return int(rate)
        raise TypeError(f"rate={rate!r}: expected a positive int (Hz)")
    if rate <= 0:
        raise ValueError(f"rate={rate}: must be positive")
    return int(rate)


def _as_block(x: Any, name: str, channels: int | None = None) -> np.ndarray:
    """Checks dtype and shape; returns a C-contiguous (frames, channels) view or copy."""
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array, got {type(x).__name__}")
    if x.dtype.name not in DTYPES:
        raise TypeError(f"{name}: dtype {x.dtype.name} is not supported; use one of {DTYPES}")
    if x.ndim == 1:
        x = x.reshape(-1, 1)
    elif x.ndim != 2:
        raise ValueError(f"{name}: expected shape (n,) or (n, channels), got {x.shape}")
    if x.shape[0] == 0:
        raise ValueError(f"{name}: is empty (shape {x.shape}); it must hold at least one frame")
    if x.shape[1] == 0:
        raise ValueError(f"{name}: has 0 channels (shape {x.shape})")
    if channels is not None and x.shape[1] != channels:
        raise ValueError(f"{name}: has {x.shape[1]} channels, expected {channels}")
    if not x.dtype.isnative:
        x = x.astype(x.dtype.newbyteorder("="))
    return np.ascontiguousarray(x)


def _check_mask(mask: Any, channels: int) -> list[bool] | None:
    if mask is None:
        return None
    if isinstance(mask, (str, bytes)):
        raise TypeError(f"channel_mask={mask!r}: expected a sequence of bools")
    try:
        items = list(mask)
    except TypeError:
        raise TypeError(f"channel_mask={mask!r}: expected a sequence of bools") from None
    if len(items) != channels:
        raise ValueError(
            f"channel_mask={items!r}: has {len(items)} entries, expected {channels} (one per "
            "channel)"
        )
    for v in items:
        if not isinstance(v, (bool, np.bool_)):
            raise TypeError(f"channel_mask={items!r}: entries must be bools, got {v!r}")
    out = [bool(v) for v in items]
    if not any(out):
        raise ValueError(f"channel_mask={out!r}: leaves out every channel")
    return out


def _check_config(config: Any) -> FrontendConfig:
    if config is None:
        return FrontendConfig.preset("paper16k")
    if isinstance(config, str):
        return FrontendConfig.preset(config)
    if not isinstance(config, FrontendConfig):
        raise TypeError(f"config: expected a FrontendConfig, got {type(config).__name__}")
    return config


# -- batch API ---------------------------------------------------------------------------------


def spectrogram(
    samples: np.ndarray,
    rate: int,
    config: FrontendConfig | str | None = None,
    channel_mask: Sequence[bool] | None = None,
) -> np.ndarray:
    """Spectrogram (1, T, F) float32 of the window ending at the last sample of `samples`.

    `samples` is (n, channels) or (n,) in int16/uint16/int32/float32 at capture `rate`.
    Equals `StreamingFrontend.window().spectrogram` after pushing the same samples.
    """
    cfg = _check_config(config)
    block = _as_block(samples, "samples")
    rate = _check_rate(rate)
    mask = _check_mask(channel_mask, block.shape[1])
    ends = np.array([block.shape[0]], dtype=np.int64)
    out = _native.spectrogram_batch(cfg._compiled, block, rate, ends, mask, 1)
    return out[0]


def spectrogram_batch(
    samples: np.ndarray,
    rate: int,
    config: FrontendConfig | str | None,
    end_samples: Sequence[int] | np.ndarray,
    channel_mask: Sequence[bool] | None = None,
    *,
    threads: int | None = None,
) -> np.ndarray:
    """Spectrograms (N, 1, T, F) float32 of the windows of one recording that end at the given
    capture-rate sample indices (exclusive ends), computed in parallel; each shared frame is
    computed once. Element i equals what `StreamingFrontend` returns after being pushed
    `samples[:end_samples[i]]`.
    """
    cfg = _check_config(config)
    block = _as_block(samples, "samples")
    rate = _check_rate(rate)
    mask = _check_mask(channel_mask, block.shape[1])
    ends_arr = np.asarray(end_samples)
    if ends_arr.ndim != 1:
        raise ValueError(f"end_samples: expected a 1-D sequence, got shape {ends_arr.shape}")
    if ends_arr.size and not np.issubdtype(ends_arr.dtype, np.integer):
        raise TypeError(f"end_samples: expected integers, got dtype {ends_arr.dtype}")
    ends_arr = np.ascontiguousarray(ends_arr, dtype=np.int64)
    if threads is None:
        import os

        threads = max(1, min(os.cpu_count() or 1, 16))
    elif isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads={threads!r}: must be a positive int")
    return _native.spectrogram_batch(cfg._compiled, block, rate, ends_arr, mask, threads)


def resample(x: np.ndarray, orig_freq: int, new_freq: int) -> np.ndarray:
    """One-shot resampling of a mono float32 signal, equal to torchaudio.functional.resample
    with its defaults (Hann-windowed sinc, width 6, rolloff 0.99). For tests and tools."""
    if not isinstance(x, np.ndarray) or x.dtype != np.float32 or x.ndim != 1:
        raise TypeError("x: expected a 1-D float32 numpy array")
    return _native.resample(np.ascontiguousarray(x), _check_rate(orig_freq), _check_rate(new_freq))


class Resampler:
    """Streaming mono resampler with torchaudio's filter; `push` returns the outputs each block
    completes, `finish` the rest, so the concatenation equals `resample` of the whole signal."""

    def __init__(self, orig_freq: int, new_freq: int) -> None:
        self.orig_freq = _check_rate(orig_freq)
        self.new_freq = _check_rate(new_freq)
        self._r = _native.NativeResampler(self.orig_freq, self.new_freq)

    def push(self, x: np.ndarray) -> np.ndarray:
        if not isinstance(x, np.ndarray) or x.dtype != np.float32 or x.ndim != 1:
            raise TypeError("x: expected a 1-D float32 numpy array")
        return self._r.push(np.ascontiguousarray(x))

    def finish(self) -> np.ndarray:
        return self._r.finish()


def model_samples_complete(n: int, rate: int, config: FrontendConfig | str | None = None) -> int:
    """Model-rate samples that exist after `n` capture samples at `rate`: those whose resampler
    support lies entirely before `n` (the window after `n` is built from exactly these)."""
    cfg = _check_config(config)
    return int(cfg._compiled.model_samples_complete(_check_rate(rate), int(n)))


# -- streaming API -----------------------------------------------------------------------------


class AudioWindow(NamedTuple):
    """One streaming window."""

    spectrogram: np.ndarray  # (1, T, F) float32
    end_sample: int  # capture-rate index (exclusive) of the end of what was pushed
    real_fraction: float  # share of the window's span that is real signal
    gap_samples: int  # capture samples of gap fill (counter jumps) inside the window


class StreamingFrontend:
    """Incremental frontend for one capture stream: `push` blocks, read `window()`.

    Only the frames that new samples complete are computed. A block may carry the capture
    index of its first sample (a jump forward is a gap, zero-filled and reported in
    `real_fraction`; going backwards or repeating is an error) and the monotonic capture time
    of its first sample (fitted into a clock: `time_of_sample` / `sample_at_time`). A rejected
    block leaves the state unchanged.
    """

    def __init__(
        self,
        config: FrontendConfig | str | None,
        channels: int,
        rate: int,
        dtype: str | np.dtype = "int16",
        channel_mask: Sequence[bool] | None = None,
        history_s: float = 0.5,
    ) -> None:
        self.config = _check_config(config)
        if isinstance(history_s, bool) or not isinstance(history_s, numbers.Real):
            raise TypeError(f"history_s={history_s!r}: expected seconds (float)")
        if not (math.isfinite(history_s) and 0.0 <= history_s <= 60.0):
            raise ValueError(f"history_s={history_s!r}: must be in 0..60 seconds")
        self.history_s = float(history_s)
        if isinstance(channels, bool) or not isinstance(channels, numbers.Integral):
            raise TypeError(f"channels={channels!r}: expected a positive int")
        if channels <= 0:
            raise ValueError(f"channels={channels}: must be positive")
        self.channels = int(channels)
        self.rate = _check_rate(rate)
        try:
            dt = np.dtype(dtype)
        except TypeError:
            raise TypeError(f"dtype={dtype!r}: not a numpy dtype") from None
        if dt.name not in DTYPES:
            raise TypeError(f"dtype={dt.name}: not supported; use one of {DTYPES}")
        self.dtype = dt
        self.channel_mask = _check_mask(channel_mask, self.channels)
        self._stream = _native.NativeStream(
            self.config._compiled,
            self.channels,
            self.rate,
            self.channel_mask,
            math.ceil(self.history_s * self.config.model_rate_hz),
        )

    def push(
        self,
        block: np.ndarray,
        first_sample_index: int | None = None,
        capture_time: float | None = None,
    ) -> None:
        """Adds a (frames, channels) block (or (frames,) when mono) of the stream's dtype."""
        if isinstance(block, np.ndarray) and block.dtype != self.dtype:
            raise TypeError(
                f"block: dtype {block.dtype.name} does not match the stream's dtype "
                f"{self.dtype.name}"
            )
        if isinstance(block, np.ndarray) and block.ndim == 1 and self.channels != 1:
            raise ValueError(
                f"block: shape {block.shape} is mono but the stream has {self.channels} channels"
            )
        arr = _as_block(block, "block", self.channels)
        idx = None
        if first_sample_index is not None:
            if isinstance(first_sample_index, bool) or not isinstance(
                first_sample_index, numbers.Integral
            ):
                raise TypeError(f"first_sample_index={first_sample_index!r}: expected an int")
            idx = int(first_sample_index)
            if not 0 <= idx < 2**62:
                raise ValueError(f"first_sample_index={idx}: must be in 0..2**62")
        t = None
        if capture_time is not None:
            if isinstance(capture_time, bool) or not isinstance(capture_time, numbers.Real):
                raise TypeError(f"capture_time={capture_time!r}: expected a float (seconds)")
            t = float(capture_time)
            if not math.isfinite(t):
                raise ValueError(f"capture_time={capture_time!r}: must be finite")
        self._stream.push(arr, idx, t)

    def window(self, end_sample: int | None = None) -> AudioWindow:
        """The spectrogram of the window ending at capture index `end_sample` (exclusive;
        default: everything pushed so far).

        An earlier end serves a server that must end the window at a frame's capture time
        while newer audio has already arrived; it equals `spectrogram_batch` at that end (and a
        stream pushed only up to it). It must lie in `earliest_end_sample..next_sample_index`
        (at least `history_s` back is retained), else ValueError.
        """
        if end_sample is None:
            spec, end, real, gap = self._stream.window()
        else:
            if isinstance(end_sample, bool) or not isinstance(end_sample, numbers.Integral):
                raise TypeError(f"end_sample={end_sample!r}: expected an int")
            try:
                spec, end, real, gap = self._stream.window(int(end_sample))
            except OverflowError:
                raise ValueError(f"end_sample={end_sample}: out of range") from None
        return AudioWindow(spec, int(end), float(real), int(gap))

    @property
    def earliest_end_sample(self) -> int:
        """The earliest end `window(end_sample=...)` accepts now (retained history)."""
        return int(self._stream.earliest_end_sample)

    @property
    def next_sample_index(self) -> int:
        """Capture index the next block is expected to start at."""
        return int(self._stream.next_sample_index)

    @property
    def total_gap_samples(self) -> int:
        return int(self._stream.total_gap_samples)

    @property
    def fitted_rate_hz(self) -> float:
        """The capture rate fitted from capture times (nominal until two times are known)."""
        return float(self._stream.fitted_rate_hz)

    def time_of_sample(self, n: float) -> float:
        """Monotonic capture time of capture sample `n`, from the fitted clock."""
        t = self._stream.time_of_sample(float(n))
        if t is None:
            raise ValueError("time_of_sample: no block with a capture_time was pushed yet")
        return float(t)

    def sample_at_time(self, t: float) -> int:
        """Capture sample index (rounded) captured at monotonic time `t`."""
        if isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(t):
            raise ValueError(f"t={t!r}: expected a finite time in seconds")
        n = self._stream.sample_at_time(float(t))
        if n is None:
            raise ValueError("sample_at_time: no block with a capture_time was pushed yet")
        return round(n)
