"""ONNX Runtime policy from a bundle (no torch): vision, audio and fusion sessions.

The three graphs are separate so a streaming server can cache per-frame vision embeddings and a
tick only encodes new frames. Everything that shapes the inputs (frontend config, image spec,
frame offsets, normalisation) comes from the bundle's manifest, never from constants here.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bundle import (
    BundleError,
    bundle_id,
    graph_spec,
    load_manifest,
    verify_bundle,
)

__all__ = [
    "ActResult",
    "BundlePolicy",
    "default_threads",
    "default_workers",
    "frame_indices",
    "select_frame_indices",
]


def default_threads() -> int:
    """ONNX Runtime intra-op threads when none is configured: the CPU count, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


def default_workers(threads: int) -> int:
    """Server inference workers when none is configured: as many as fill the CPUs at ``threads``
    each (1 on a 2-core machine). More would put two jobs' threads on one core, and a parallel
    operator then waits for its descheduled thread: on 2 cores, 2 workers x 2 threads gave a
    1-session p99 of 40-45 ms where 1 x 2 gave 30 ms (`python -m ht_service.bench serve`)."""
    return max(1, (os.cpu_count() or 1) // max(1, int(threads)))


def frame_indices(
    frame_times: np.ndarray | Sequence[float],
    t_obs: np.ndarray | Sequence[float],
    offsets: Sequence[int],
    camera_rate_hz: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The frames observations at times ``t_obs`` look at: ``(cur (T,), idx (T, n_offsets))``.

    ``cur`` is the latest frame captured at or before each time (the first frame if none is);
    for offset k the frame nearest to ``frame_times[cur] + k / camera_rate_hz``, never one after
    ``cur``; before the first frame, the first frame (the paper's "repeat the first frame"). This
    is the same definition as training's ``ht_service.policy.dataset.frame_indices_for_steps``
    (a test holds them equal); the streaming server and scoring use it, so all agree.
    """
    ft = np.asarray(frame_times, dtype=np.float64)
    if ft.ndim != 1 or ft.size == 0:
        raise ValueError(f"frame_times must be a non-empty 1-D sequence, got shape {ft.shape}")
    if not camera_rate_hz > 0:
        raise ValueError(f"camera_rate_hz must be positive, got {camera_rate_hz!r}")
    t = np.atleast_1d(np.asarray(t_obs, dtype=np.float64))
    cur = np.clip(np.searchsorted(ft, t + 1e-9, side="right") - 1, 0, ft.size - 1)
    targets = ft[cur][:, None] + np.asarray(offsets, dtype=np.float64)[None, :] / camera_rate_hz
    hi = np.clip(np.searchsorted(ft, targets), 0, ft.size - 1)
    lo = np.clip(hi - 1, 0, ft.size - 1)
    nearest = np.where(np.abs(ft[lo] - targets) <= np.abs(ft[hi] - targets), lo, hi)
    nearest = np.minimum(nearest, cur[:, None])
    return cur.astype(np.int64), nearest.astype(np.int64)


def select_frame_indices(
    frame_times: np.ndarray | Sequence[float],
    t_obs: float,
    offsets: Sequence[int],
    camera_rate_hz: float,
) -> list[int]:
    """:func:`frame_indices` for one observation time: one frame index per offset."""
    _, idx = frame_indices(frame_times, [t_obs], offsets, camera_rate_hz)
    return [int(i) for i in idx[0]]


@dataclass
class ActResult:
    """One chunk with the per-stage timings (milliseconds)."""

    actions: np.ndarray  # (H, 6) float32, robot units
    timings: dict[str, float] = field(default_factory=dict)
    audio_real_fraction: float = 1.0


def _session(path: Path, threads: int) -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    # idle intra-op threads sleep instead of spinning: spinning threads take the cores that the
    # other inference workers and the event loop need (measured: 2 spinning threads made the
    # vision encoder slower than 1 thread on a 2-core machine)
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class BundlePolicy:
    """A bundle loaded into ONNX Runtime.

    ``threads`` is ONNX Runtime's intra-op thread count per graph (default
    :func:`default_threads`). Sessions are safe to call from several threads at once.
    ``verify`` re-checks the file hashes before loading (cheap next to loading).
    """

    def __init__(
        self, bundle_dir: str | Path, *, threads: int | None = None, verify: bool = True
    ) -> None:
        self.bundle_dir = Path(bundle_dir)
        if verify:
            report = verify_bundle(self.bundle_dir, check_graphs=False)
            if not report.ok:
                raise BundleError(
                    f"bundle {self.bundle_dir} failed verification: {report.problems}"
                )
        self.manifest: dict[str, Any] = load_manifest(self.bundle_dir)
        self.bundle_id = bundle_id(self.bundle_dir)
        self.threads = int(threads) if threads else default_threads()
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads!r}")
        m = self.manifest
        self.variant: str = m["variant"]
        self.uses_audio: bool = self.variant != "vision_only"
        self.horizon: int = int(m["horizon"])
        self.default_h: int = int(m["default_h"])
        self.control_rate_hz: float = float(m["control_rate_hz"])
        self.camera_rate_hz: float = float(m["camera_rate_hz"])
        self.frame_offsets: list[int] = [int(o) for o in m["frame_offsets"]]
        self.vision_dim: int = int(m["vision_dim"])
        self.audio_dim: int | None = None if m["audio_dim"] is None else int(m["audio_dim"])
        an = m["action_normalization"]
        self.action_mean = np.asarray(an["mean"], dtype=np.float32)
        self.action_std = np.asarray(an["std"], dtype=np.float32)
        self._graphs: dict[str, Any] = {}
        for role in ("vision", "audio", "fusion"):
            g = graph_spec(m, role)
            if g is None or (role == "audio" and not self.uses_audio):
                continue
            sess = _session(self.bundle_dir / g["file"], self.threads)
            names = [i.name for i in sess.get_inputs()]
            want = [i["name"] for i in g["inputs"]]
            if names != want:
                raise BundleError(f"graph {role} has inputs {names}, the manifest says {want}")
            self._graphs[role] = sess
        self._image_spec: Any = None
        self._frontend_config: Any = None

    # -- configuration objects (lazy: keeps `import ht_service.runtime` light) --------------

    @property
    def image_spec(self) -> Any:
        """The bundle's :class:`ht_service.imaging.ImageSpec`."""
        if self._image_spec is None:
            from ht_service.imaging import ImageSpec

            self._image_spec = ImageSpec.from_dict(self.manifest["image"])
        return self._image_spec

    @property
    def frontend_config(self) -> Any:
        """The bundle's :class:`ht_service.frontend.FrontendConfig` (with its normalisation)."""
        if self._frontend_config is None:
            from ht_service.frontend import FrontendConfig

            self._frontend_config = FrontendConfig.from_dict(self.manifest["frontend"])
        return self._frontend_config

    @property
    def audio_window_s(self) -> float | None:
        """Length of the model's audio window in seconds (None for a vision-only bundle)."""
        if not self.uses_audio:
            return None
        return float(self.frontend_config.span_seconds())

    # -- the three graphs -------------------------------------------------------------------

    def embed_frames(self, images: np.ndarray) -> np.ndarray:
        """Preprocessed frames float32 (N, 3, S, S) in 0..255 -> embeddings (N, E)."""
        x = np.ascontiguousarray(images, dtype=np.float32)
        crop = self.manifest["image"]["crop"]
        if x.ndim != 4 or x.shape[1:] != (3, crop, crop):
            raise ValueError(f"images must be (N, 3, {crop}, {crop}), got {x.shape}")
        if x.shape[0] == 0:
            return np.zeros((0, self.vision_dim), np.float32)
        return self._graphs["vision"].run(None, {"images": x})[0]

    def embed_audio(self, spec: np.ndarray) -> np.ndarray:
        """Spectrograms float32 (N, 1, T, F) -> embeddings (N, E)."""
        if not self.uses_audio:
            raise ValueError(f"bundle variant {self.variant!r} has no audio encoder")
        x = np.ascontiguousarray(spec, dtype=np.float32)
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4 or x.shape[1] != 1:
            raise ValueError(f"spec must be (N, 1, T, F), got {x.shape}")
        return self._graphs["audio"].run(None, {"spec": x})[0]

    def head_normalized(self, frame_emb: np.ndarray, audio_emb: np.ndarray | None) -> np.ndarray:
        """Fusion head: (B, 4, E), (B, E) -> normalised actions (B, H, 6)."""
        fe = np.ascontiguousarray(frame_emb, dtype=np.float32)
        n = len(self.frame_offsets)
        if fe.ndim != 3 or fe.shape[1:] != (n, self.vision_dim):
            raise ValueError(f"frame_emb must be (B, {n}, {self.vision_dim}), got {fe.shape}")
        feeds = {"frame_emb": fe}
        if self.uses_audio:
            if audio_emb is None:
                raise ValueError("audio_emb is required for an audio bundle")
            ae = np.ascontiguousarray(audio_emb, dtype=np.float32)
            if ae.shape != (fe.shape[0], self.audio_dim):
                raise ValueError(f"audio_emb must be ({fe.shape[0]}, {self.audio_dim})")
            feeds["audio_emb"] = ae
        return self._graphs["fusion"].run(None, feeds)[0]

    def denormalize(self, actions_norm: np.ndarray) -> np.ndarray:
        """Normalised actions -> robot units (x * std + mean per dimension)."""
        return (actions_norm * self.action_std + self.action_mean).astype(np.float32)

    def head(self, frame_emb: np.ndarray, audio_emb: np.ndarray | None) -> np.ndarray:
        """Fusion head -> actions (B, H, 6) in robot units."""
        return self.denormalize(self.head_normalized(frame_emb, audio_emb))

    # -- preprocessing (the training definitions, from the manifest) -----------------------

    def preprocess_frames(self, frames_rgb: Sequence[np.ndarray]) -> np.ndarray:
        """RGB uint8 (H, W, 3) frames -> float32 (N, 3, S, S) exactly as in training."""
        from ht_service.imaging import preprocess

        return np.stack([preprocess(f, self.image_spec) for f in frames_rgb])

    def spectrogram(
        self, samples: np.ndarray, rate: int, channel_mask: Sequence[bool] | None = None
    ) -> np.ndarray:
        """Capture samples -> (1, T, F): the window ending at the last sample."""
        from ht_service.frontend import spectrogram

        mask = None if channel_mask is None else np.asarray(channel_mask, dtype=bool)
        return spectrogram(samples, int(rate), self.frontend_config, channel_mask=mask)

    def act(
        self,
        frames_rgb: Sequence[np.ndarray],
        samples: np.ndarray | None,
        rate: int | None,
        channel_mask: Sequence[bool] | None = None,
    ) -> np.ndarray:
        """One observation -> actions (H, 6) in robot units.

        ``frames_rgb``: the frames at the bundle's frame offsets, oldest first, RGB uint8.
        ``samples``: capture audio (n, channels) whose last sample ends the audio window.
        """
        return self.act_detailed(frames_rgb, samples, rate, channel_mask).actions

    def act_detailed(
        self,
        frames_rgb: Sequence[np.ndarray],
        samples: np.ndarray | None,
        rate: int | None,
        channel_mask: Sequence[bool] | None = None,
    ) -> ActResult:
        """:meth:`act` plus per-stage timings (ms)."""
        n = len(self.frame_offsets)
        if len(frames_rgb) != n:
            raise ValueError(f"frames_rgb must hold {n} frames, got {len(frames_rgb)}")
        t0 = time.perf_counter()
        images = self.preprocess_frames(frames_rgb)
        t1 = time.perf_counter()
        spec = None
        if self.uses_audio:
            if samples is None or rate is None:
                raise ValueError("samples and rate are required for an audio bundle")
            spec = self.spectrogram(samples, rate, channel_mask)
        t2 = time.perf_counter()
        frame_emb = self.embed_frames(images)
        t3 = time.perf_counter()
        audio_emb = self.embed_audio(spec[None]) if spec is not None else None
        t4 = time.perf_counter()
        actions = self.head(frame_emb[None], audio_emb)[0]
        t5 = time.perf_counter()
        timings = {
            "decode_ms": (t1 - t0) * 1e3,
            "frontend_ms": (t2 - t1) * 1e3,
            "vision_ms": (t3 - t2) * 1e3,
            "audio_ms": (t4 - t3) * 1e3,
            "head_ms": (t5 - t4) * 1e3,
            "frames_encoded": float(n),
            "frames_cached": 0.0,
        }
        real = 1.0
        if self.uses_audio and samples is not None and rate:
            window_s = self.audio_window_s or 0.0
            real = float(min(1.0, len(samples) / (window_s * float(rate)))) if window_s else 1.0
        return ActResult(actions=actions, timings=timings, audio_real_fraction=real)

    def warm_up(self) -> None:
        """Run every graph once so the first real request does not pay for lazy init."""
        crop = self.manifest["image"]["crop"]
        n = len(self.frame_offsets)
        frames = self.embed_frames(np.zeros((n, 3, crop, crop), np.float32))
        audio = None
        if self.uses_audio:
            shape = self.manifest["graphs"]["audio"]["inputs"][0]["shape"]
            t, f = int(shape[2]), int(shape[3])
            audio = self.embed_audio(np.zeros((1, 1, t, f), np.float32))
        self.head(frames[None], audio)
