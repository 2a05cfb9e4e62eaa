"""Sensor sources behind `client.interfaces.SensorSource`.

- `client.sources.audio.SoundDeviceAudio`: the multi-channel contact-mic interface (sounddevice,
  import-guarded), timestamped from its sample counter, overflows reported;
- `client.sources.camera.OpenCVCamera` / `RealSenseCamera` (import-guarded);
- `client.sources.replay.EpisodeReplay`: an episode file played back on a clock;
- `CombinedSensors`: one audio source and one camera as a single `SensorSource`.

The simulator's sensors are `client.sim.SimSensors`.
"""

from __future__ import annotations

from client.interfaces import SensorPacket, SensorSource


class CombinedSensors(SensorSource):
    """An audio-only source and a camera-only source polled together."""

    def __init__(self, audio: SensorSource, camera: SensorSource) -> None:
        self.audio = audio
        self.camera = camera
        self.audio_rate_hz = audio.audio_rate_hz
        self.audio_channels = audio.audio_channels
        self.audio_dtype = audio.audio_dtype
        self.camera_rate_hz = camera.camera_rate_hz

    def poll(self) -> SensorPacket:
        a = self.audio.poll()
        c = self.camera.poll()
        return SensorPacket(audio=a.audio, frames=c.frames)

    def close(self) -> None:
        try:
            self.audio.close()
        finally:
            self.camera.close()
