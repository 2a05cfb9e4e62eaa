"""Cameras behind `SensorSource` (frames only), import-guarded.

Each frame is stamped with the host clock when the driver hands it over (so a camera's fixed
exposure-to-delivery delay shows up as a constant offset, which the episode's calibration can
record). Frames are JPEG-encoded on the robot side: the stream and the episode files both carry
JPEG, as in training.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any

import numpy as np

from client.clocks import WallClock
from client.interfaces import CameraFrame, Clock, SensorPacket, SensorSource

log = logging.getLogger(__name__)


def _encode(rgb: np.ndarray, quality: int) -> bytes:
    from ht_service.imaging import encode_jpeg

    return encode_jpeg(rgb, quality=quality)


class _ThreadedCamera(SensorSource):
    """A grab thread that fills a small queue; `poll` drains it. The queue is bounded so a
    stalled consumer drops old frames rather than growing memory (a dropped frame is counted)."""

    audio_rate_hz = 0
    audio_channels = 0
    audio_dtype = "int16"

    def __init__(self, clock: Clock | None, fps: float, jpeg_quality: int) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {jpeg_quality}")
        self.clock = clock or WallClock()
        self.camera_rate_hz = float(fps)
        self.jpeg_quality = int(jpeg_quality)
        self.dropped = 0
        self._index = 0
        self._queue: queue.Queue[CameraFrame] = queue.Queue(maxsize=int(fps * 2))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)

    def _grab(self) -> tuple[np.ndarray, float] | None:  # pragma: no cover - device specific
        raise NotImplementedError

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                got = self._grab()
            except Exception as exc:
                log.error("camera: grab failed: %r", exc)
                self._stop.wait(0.1)
                continue
            if got is None:
                continue
            rgb, t = got
            frame = CameraFrame(_encode(rgb, self.jpeg_quality), t, self._index)
            self._index += 1
            try:
                self._queue.put_nowait(frame)
            except queue.Full:
                self.dropped += 1
                self._queue.get_nowait()
                self._queue.put_nowait(frame)

    def poll(self) -> SensorPacket:
        frames = []
        while True:
            try:
                frames.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return SensorPacket(frames=frames)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._release()

    def _release(self) -> None:  # pragma: no cover - device specific
        """Free the device once the grab thread has stopped."""
        raise NotImplementedError


class OpenCVCamera(_ThreadedCamera):
    """A UVC camera through OpenCV (`pip install opencv-python-headless`)."""

    def __init__(
        self,
        index: int | str = 0,
        *,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        jpeg_quality: int = 90,
        clock: Clock | None = None,
    ) -> None:
        try:
            import cv2
        except ImportError as exc:
            raise RuntimeError(
                "OpenCVCamera needs OpenCV (pip install opencv-python-headless)"
            ) from exc
        super().__init__(clock, fps, jpeg_quality)
        self._cv2 = cv2
        self._cap = cv2.VideoCapture(index)
        if not self._cap.isOpened():
            raise RuntimeError(f"cannot open camera {index!r}")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._cap.set(cv2.CAP_PROP_FPS, fps)
        self._thread.start()

    def _grab(self) -> tuple[np.ndarray, float] | None:
        ok, bgr = self._cap.read()
        t = self.clock.now()
        if not ok:
            return None
        return bgr[:, :, ::-1].copy(), t

    def _release(self) -> None:
        self._cap.release()


class RealSenseCamera(_ThreadedCamera):
    """An Intel RealSense colour stream (the paper's D435) through pyrealsense2."""

    def __init__(
        self,
        *,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        serial: str | None = None,
        jpeg_quality: int = 90,
        clock: Clock | None = None,
    ) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            raise RuntimeError(
                "RealSenseCamera needs pyrealsense2 (pip install pyrealsense2)"
            ) from exc
        super().__init__(clock, float(fps), jpeg_quality)
        self._rs: Any = rs
        self._pipeline = rs.pipeline()
        config = rs.config()
        if serial is not None:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self._pipeline.start(config)
        self._thread.start()

    def _grab(self) -> tuple[np.ndarray, float] | None:
        frames = self._pipeline.wait_for_frames(1000)
        t = self.clock.now()
        color = frames.get_color_frame()
        if not color:
            return None
        return np.asanyarray(color.get_data()).copy(), t

    def _release(self) -> None:
        self._pipeline.stop()
