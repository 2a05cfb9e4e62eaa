"""Contact-microphone capture through sounddevice (PortAudio), import-guarded.

Why the sample counter: callback wake-up times jitter by milliseconds, while the converter's
sample clock is steady. So each block's capture time is ``t_anchor + first_sample / rate``,
anchored once on the first callback (the callback time minus the block length and the input
latency PortAudio reports). Overflows (PortAudio's input_overflow flag: the host dropped input)
are counted, flagged on the next block, and the counter is advanced over the estimated gap so
the server's frontend sees the hole instead of silently splicing audio together.

If the device does not support the requested rate, the stream opens at the device's native
rate and `audio_rate_hz` reports it: the session's hello declares the real capture rate and
the service's frontend resamples to the model rate (the same polyphase resampler used in
training), so nothing is resampled twice.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any

import numpy as np

from client.clocks import WallClock
from client.interfaces import AudioBlock, Clock, SensorPacket, SensorSource

log = logging.getLogger(__name__)

DTYPES = ("int16", "int32", "float32")  # what PortAudio delivers; uint16 ADC codes need a driver


def import_sounddevice() -> Any:
    try:
        import sounddevice
    except (ImportError, OSError) as exc:  # OSError: the PortAudio library is missing
        raise RuntimeError(
            "audio capture needs the 'sounddevice' package and PortAudio "
            "(pip install sounddevice; apt-get install libportaudio2)"
        ) from exc
    return sounddevice


def choose_rate(sd: Any, device: int | str | None, channels: int, dtype: str, rate_hz: int) -> int:
    """The requested rate if the device takes it, else the device's native rate."""
    try:
        sd.check_input_settings(device=device, channels=channels, dtype=dtype, samplerate=rate_hz)
        return int(rate_hz)
    except Exception as exc:
        info = sd.query_devices(device, "input")
        native = round(float(info["default_samplerate"]))
        log.warning(
            "input device %r does not support %d Hz (%s); capturing at its native %d Hz",
            info.get("name", device),
            rate_hz,
            exc,
            native,
        )
        sd.check_input_settings(device=device, channels=channels, dtype=dtype, samplerate=native)
        return native


class BlockStamper:
    """Turns (frames, callback time, overflow flag) into sample-counter timestamps. Separate
    from the PortAudio stream so the timing rules are testable without a device."""

    def __init__(self, rate_hz: int, input_latency_s: float = 0.0) -> None:
        self.rate_hz = int(rate_hz)
        self.input_latency_s = float(input_latency_s)
        self.next_index = 0
        self.anchor_s: float | None = None
        self.overflows = 0
        self.gap_samples = 0

    def stamp(self, frames: int, callback_time_s: float, overflowed: bool) -> tuple[int, float]:
        """(first_sample_index, capture_time_s) of a block that just arrived."""
        if self.anchor_s is None:
            self.anchor_s = callback_time_s - frames / self.rate_hz - self.input_latency_s
        if overflowed:
            self.overflows += 1
            expected_end = self.anchor_s + (self.next_index + frames) / self.rate_hz
            arrived_end = callback_time_s - self.input_latency_s
            lost = round((arrived_end - expected_end) * self.rate_hz)
            # Less than half a block late is callback jitter, not lost input.
            if lost > frames // 2:
                self.next_index += lost
                self.gap_samples += lost
        first = self.next_index
        self.next_index += frames
        return first, self.anchor_s + first / self.rate_hz


class SoundDeviceAudio(SensorSource):
    """Multi-channel capture; `poll()` returns the blocks captured since the last poll."""

    camera_rate_hz = 0.0

    def __init__(
        self,
        *,
        device: int | str | None = None,
        channels: int = 4,
        rate_hz: int = 32000,
        dtype: str = "int16",
        blocksize: int = 0,
        clock: Clock | None = None,
        latency: str | float = "low",
    ) -> None:
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
        if channels < 1:
            raise ValueError(f"channels must be >= 1, got {channels}")
        sd = import_sounddevice()
        self.clock = clock or WallClock()
        self.audio_channels = int(channels)
        self.audio_dtype = dtype
        self.audio_rate_hz = choose_rate(sd, device, channels, dtype, rate_hz)
        self._queue: queue.SimpleQueue[AudioBlock] = queue.SimpleQueue()
        self._pending_overflow = False
        self._lock = threading.Lock()
        self._stream = sd.InputStream(
            device=device,
            channels=channels,
            samplerate=self.audio_rate_hz,
            dtype=dtype,
            blocksize=blocksize,
            latency=latency,
            callback=self._callback,
        )
        self.stamper = BlockStamper(self.audio_rate_hz, float(self._stream.latency))
        self._stream.start()

    def _callback(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        now = self.clock.now()
        overflowed = bool(getattr(status, "input_overflow", False))
        with self._lock:
            first, t = self.stamper.stamp(frames, now, overflowed)
        self._queue.put(AudioBlock(indata.copy(), first, t, overflowed))

    @property
    def overflows(self) -> int:
        return self.stamper.overflows

    def poll(self) -> SensorPacket:
        blocks = []
        while True:
            try:
                blocks.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return SensorPacket(audio=blocks)

    def close(self) -> None:
        self._stream.stop()
        self._stream.close()


def list_input_devices() -> list[dict]:
    sd = import_sounddevice()
    return [
        dict(d, index=i) for i, d in enumerate(sd.query_devices()) if d["max_input_channels"] > 0
    ]
