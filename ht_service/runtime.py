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
    bundle_precision,
    graph_spec,
    load_manifest,
    verify_bundle,
)

__all__ = [
    "DEVICE_PROVIDERS",
    "ActResult",
    "BundlePolicy",
    "Device",
    "DeviceError",
    "default_threads",
    "default_workers",
    "execution_providers",
    "frame_indices",
    "parse_device",
    "select_frame_indices",
]


# Device kind -> the ONNX Runtime execution provider that runs it (docs/serving.md, "Precision and
# GPUs"). CUDA and TensorRT come with the `gpu` extra (onnxruntime-gpu), not with onnxruntime.
DEVICE_PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
GPU_EXTRA_HINT = (
    "install the gpu extra and keep only the GPU build (onnxruntime and onnxruntime-gpu install "
    "the same module): pip install 'hearing-touch[gpu]' && pip uninstall -y onnxruntime "
    "onnxruntime-gpu && pip install 'onnxruntime-gpu[cuda,cudnn]>=1.20'"
)


class DeviceError(RuntimeError):
    """The requested device cannot be used by this ONNX Runtime (its provider is missing, or
    ONNX Runtime fell back to another)."""


@dataclass(frozen=True)
class Device:
    """Where the graphs run: ``cpu``, ``cuda:N`` or ``tensorrt:N`` (N = the GPU index)."""

    kind: str = "cpu"
    index: int = 0

    @property
    def gpu(self) -> bool:
        return self.kind != "cpu"

    @property
    def provider(self) -> str:
        return DEVICE_PROVIDERS[self.kind]

    def __str__(self) -> str:
        return "cpu" if self.kind == "cpu" else f"{self.kind}:{self.index}"


def parse_device(text: str | Device | None) -> Device:
    """``cpu`` | ``cuda`` | ``cuda:N`` | ``tensorrt`` | ``tensorrt:N`` (case-insensitive; None
    is cpu) -> :class:`Device`. Raises ValueError naming the accepted forms."""
    if isinstance(text, Device):
        return text
    raw = "cpu" if text is None else str(text).strip().lower()
    kind, sep, idx = raw.partition(":")
    if kind not in DEVICE_PROVIDERS or (kind == "cpu" and sep):
        raise ValueError(f"device must be cpu, cuda, cuda:N, tensorrt or tensorrt:N, got {text!r}")
    if not sep:
        return Device(kind, 0)
    if not idx.isdigit() or len(idx) > 3:
        raise ValueError(f"device index must be a GPU number (cuda:0, cuda:1, ...), got {text!r}")
    return Device(kind, int(idx))


def execution_providers(
    device: str | Device,
    available: Sequence[str] | None = None,
    *,
    fp16: bool = False,
    trt_cache_dir: str | Path | None = None,
) -> list[tuple[str, dict[str, Any]]]:
    """The ONNX Runtime providers (name, options) for ``device``, best first, CPU last (ONNX
    Runtime places the nodes a GPU provider cannot run on the next one in the list).

    ``available`` defaults to ``onnxruntime.get_available_providers()``. Raises
    :class:`DeviceError` naming the missing provider and how to get it.
    """
    dev = parse_device(device)
    if available is None:
        import onnxruntime as ort

        available = ort.get_available_providers()
    avail = list(available)
    if dev.kind == "cpu":
        return [("CPUExecutionProvider", {})]
    need = [dev.provider] + (["CUDAExecutionProvider"] if dev.kind == "tensorrt" else [])
    missing = [p for p in need if p not in avail]
    if missing:
        raise DeviceError(
            f"device {dev} needs ONNX Runtime's {missing[0]}, which this onnxruntime does not "
            f"have (available: {', '.join(avail) or 'none'}); {GPU_EXTRA_HINT}"
        )
    import onnxruntime as ort

    if dev.provider in ort.get_available_providers() and hasattr(ort, "preload_dlls"):
        # onnxruntime-gpu >= 1.21 loads CUDA / cuDNN from NVIDIA's pip packages (or torch's);
        # if they are missing, the session check in _session names the problem
        ort.preload_dlls()
    cuda = ("CUDAExecutionProvider", {"device_id": dev.index})
    if dev.kind == "cuda":
        return [cuda, ("CPUExecutionProvider", {})]
    import tempfile

    cache = Path(trt_cache_dir) if trt_cache_dir else Path(tempfile.gettempdir()) / "ht-trt"
    trt = {
        "device_id": dev.index,
        "trt_fp16_enable": bool(fp16),
        "trt_engine_cache_enable": True,
        "trt_engine_cache_path": str(cache),
    }
    return [("TensorrtExecutionProvider", trt), cuda, ("CPUExecutionProvider", {})]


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


def _session(
    path: Path, threads: int, providers: Sequence[tuple[str, dict[str, Any]]] | None = None
) -> Any:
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
    chosen = list(providers) if providers else [("CPUExecutionProvider", {})]
    sess = ort.InferenceSession(str(path), sess_options=opts, providers=chosen)
    want = chosen[0][0]
    if sess.get_providers()[0] != want:
        # ONNX Runtime falls back to the CPU when a GPU provider fails to load (missing CUDA
        # or cuDNN libraries) and only logs it: a server must not silently serve on the CPU
        raise DeviceError(
            f"ONNX Runtime could not start {want} for {path.name} and fell back to "
            f"{sess.get_providers()[0]} (are the CUDA 12 / cuDNN 9 libraries onnxruntime-gpu "
            'needs installed? `python -c "import onnxruntime as o; o.preload_dlls()"` '
            "reports them)"
        )
    return sess


def _trt_cache(bid: str) -> Path:
    """TensorRT engine cache of one bundle (engines are built on first use, minutes for a
    ResNet-18, and reused from here by later processes)."""
    import tempfile

    return Path(tempfile.gettempdir()) / "ht-trt" / bid[:16]


class BundlePolicy:
    """A bundle loaded into ONNX Runtime.

    ``threads`` is ONNX Runtime's intra-op thread count per graph (default
    :func:`default_threads`). Sessions are safe to call from several threads at once.
    ``verify`` re-checks the file hashes before loading (cheap next to loading).
    ``device`` (:func:`parse_device`: ``cpu``, ``cuda[:N]``, ``tensorrt[:N]``) picks the
    execution provider; a provider this onnxruntime lacks raises :class:`DeviceError`.
    ``io_binding`` (default: on for a GPU) feeds the graphs through ONNX Runtime's
    ``IOBinding``: each input is copied to the GPU once, straight from the numpy array, and each
    output is written straight into host memory.
    """

    def __init__(
        self,
        bundle_dir: str | Path,
        *,
        threads: int | None = None,
        verify: bool = True,
        device: str | Device | None = None,
        io_binding: bool | None = None,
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
        self.precision: str = bundle_precision(m)
        self.device: Device = parse_device(device)
        self.io_binding: bool = self.device.gpu if io_binding is None else bool(io_binding)
        providers = execution_providers(
            self.device,
            fp16=self.precision == "fp16",
            trt_cache_dir=None if not self.device.gpu else _trt_cache(self.bundle_id),
        )
        self._graphs: dict[str, Any] = {}
        self._outputs: dict[str, str] = {}
        for role in ("vision", "audio", "fusion"):
            g = graph_spec(m, role)
            if g is None or (role == "audio" and not self.uses_audio):
                continue
            sess = _session(self.bundle_dir / g["file"], self.threads, providers)
            self._outputs[role] = sess.get_outputs()[0].name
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

    @property
    def providers(self) -> list[str]:
        """The execution providers the graphs run on, as ONNX Runtime reports them."""
        return list(self._graphs["vision"].get_providers())

    def _run(self, role: str, feeds: dict[str, np.ndarray]) -> np.ndarray:
        """One graph call: ``session.run``, or through an ``IOBinding`` (see the class doc)."""
        sess = self._graphs[role]
        if not self.io_binding:
            return sess.run(None, feeds)[0]
        import onnxruntime as ort

        binding = sess.io_binding()
        for name, arr in feeds.items():
            if self.device.gpu:
                value = ort.OrtValue.ortvalue_from_numpy(arr, "cuda", self.device.index)
                binding.bind_ortvalue_input(name, value)
            else:
                binding.bind_cpu_input(name, arr)
        binding.bind_output(self._outputs[role], "cpu")
        sess.run_with_iobinding(binding)
        return binding.copy_outputs_to_cpu()[0]

    # -- the three graphs -------------------------------------------------------------------

    def embed_frames(self, images: np.ndarray) -> np.ndarray:
        """Preprocessed frames float32 (N, 3, S, S) in 0..255 -> embeddings (N, E)."""
        x = np.ascontiguousarray(images, dtype=np.float32)
        crop = self.manifest["image"]["crop"]
        if x.ndim != 4 or x.shape[1:] != (3, crop, crop):
            raise ValueError(f"images must be (N, 3, {crop}, {crop}), got {x.shape}")
        if x.shape[0] == 0:
            return np.zeros((0, self.vision_dim), np.float32)
        return self._run("vision", {"images": x})

    def embed_audio(self, spec: np.ndarray) -> np.ndarray:
        """Spectrograms float32 (N, 1, T, F) -> embeddings (N, E)."""
        if not self.uses_audio:
            raise ValueError(f"bundle variant {self.variant!r} has no audio encoder")
        x = np.ascontiguousarray(spec, dtype=np.float32)
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4 or x.shape[1] != 1:
            raise ValueError(f"spec must be (N, 1, T, F), got {x.shape}")
        return self._run("audio", {"spec": x})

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
        return self._run("fusion", feeds)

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
