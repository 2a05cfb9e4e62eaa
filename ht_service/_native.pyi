"""Type stubs for the Rust extension `ht_service._native` (rust/py). Use it through
`ht_service.frontend`; these signatures are the binding's, not a public API."""

import numpy as np
import numpy.typing as npt

class NativeConfig:
    """A compiled FrontendConfig: window, FFT plan, filterbank, resampling filters per rate."""

    def __init__(
        self,
        *,
        model_rate_hz: int,
        n_fft: int,
        win_length: int,
        hop_length: int,
        n_frames: int,
        center: bool,
        pad_mode: str,
        window_samples: int,
        filterbank: str,
        n_mels: int,
        f_min: float,
        f_max: float,
        mel_scale: str,
        mel_norm: str | None,
        compression: str,
        amin: float,
        reference: float,
        top_db: float | None,
        log_eps: float,
        norm_mean: list[float] | None,
        norm_std: list[float] | None,
        norm_eps: float,
        adc_bias: float,
        adc_scale: float,
        lowpass_filter_width: int,
        rolloff: float,
    ) -> None: ...
    @property
    def n_bins(self) -> int: ...
    @property
    def n_frames(self) -> int: ...
    @property
    def span_samples(self) -> int: ...
    def resampler_delay(self, rate: int) -> tuple[int, int, int]:
        """(orig, new, width) of the reduced rate ratio and the filter's left padding."""
    def model_samples_complete(self, rate: int, n: int) -> int: ...

def spectrogram_batch(
    config: NativeConfig,
    samples: npt.NDArray[np.int16 | np.uint16 | np.int32 | np.float32],
    rate: int,
    ends: npt.NDArray[np.int64],
    channel_mask: list[bool] | None = None,
    threads: int = 1,
) -> npt.NDArray[np.float32]:
    """(N, 1, T, F) spectrograms of the windows ending at `ends`; samples (n, channels)."""

def resample(
    x: npt.NDArray[np.float32],
    orig_freq: int,
    new_freq: int,
    lowpass_filter_width: int = 6,
    rolloff: float = 0.99,
) -> npt.NDArray[np.float32]: ...

class NativeResampler:
    def __init__(
        self, orig_freq: int, new_freq: int, lowpass_filter_width: int = 6, rolloff: float = 0.99
    ) -> None: ...
    def push(self, x: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]: ...
    def finish(self) -> npt.NDArray[np.float32]: ...
    @property
    def consumed(self) -> int: ...

class NativeKeepWarm:
    def __init__(self, threads: int) -> None: ...
    def stop(self) -> None: ...
    @property
    def threads(self) -> int: ...
    @property
    def rounds(self) -> int: ...

class NativeStream:
    def __init__(
        self,
        config: NativeConfig,
        channels: int,
        rate: int,
        channel_mask: list[bool] | None = None,
        history: int = 0,
    ) -> None: ...
    def push(
        self,
        block: npt.NDArray[np.int16 | np.uint16 | np.int32 | np.float32],
        first_sample_index: int | None = None,
        capture_time: float | None = None,
    ) -> None: ...
    def window(
        self, end_sample: int | None = None
    ) -> tuple[npt.NDArray[np.float32], int, float, int]:
        """(spectrogram (1, T, F), end_sample, real_fraction, gap_samples)."""
    @property
    def next_sample_index(self) -> int: ...
    @property
    def earliest_end_sample(self) -> int: ...
    @property
    def total_gap_samples(self) -> int: ...
    @property
    def fitted_rate_hz(self) -> float: ...
    @property
    def clock_observations(self) -> int: ...
    def time_of_sample(self, n: float) -> float | None: ...
    def sample_at_time(self, t: float) -> float | None: ...
