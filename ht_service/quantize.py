"""Reduced-precision bundles: int8 (ONNX Runtime quantisation) and fp16, each with an accuracy
report against the float bundle it came from (no torch).

``quantize_bundle(float_bundle, out, mode="int8", calibration_episodes=[...])`` writes a new
bundle whose graphs keep the float bundle's names and float32 inputs and outputs (a client or a
server cannot tell them apart), whose manifest records the precision, the per-graph scheme and
the calibration set, and which holds ``accuracy.json``: the actions of the two bundles compared
on observations from held-out episodes, per action dimension, normalised and in robot units.

Schemes (ONNX Runtime, ``onnxruntime.quantization``; see docs/bundle.md "Precision"):

- ``static``: ``quantize_static`` in QDQ format, weights int8 per output channel, activations
  uint8 with ranges calibrated (min/max) on observations from episode files passed through the
  bundle's own preprocessing (JPEG decode, crop, the Rust frontend with the bundle's
  normalisation); the fusion head is calibrated on the float encoders' embeddings of them. The
  default for every graph. For the convolutional encoders (ResNet-18 vision, the audio CNN) it
  is ONNX Runtime's guidance and the only fast choice (a dynamically quantised Conv becomes
  ``ConvInteger``, several times slower than float32 here). For the transformer head ONNX
  Runtime advises dynamic quantisation; static is used because its output does not depend on the
  batch (a dynamic graph computes each activation's range over the whole batch of a call: the
  server runs such a graph one row per call, without cross-session batching, and scoring results
  would depend on the batch size), at an accuracy within about 10 % of dynamic's on the trained
  paper-size model (docs/serving.md);
- ``dynamic``: ``quantize_dynamic``, weights int8, activation ranges computed at run time;
- ``float``: the graph is copied unchanged.

``python -m ht_service.bench precision`` times each graph in both schemes side by side.
``fp16`` converts every graph with ``onnxruntime.transformers.float16`` (inputs and outputs kept
float32, so clients send the same arrays); it is meant for GPUs, where the CUDA and TensorRT
providers run fp16 kernels. ONNX Runtime's CPU provider runs it too (slowly, through casts),
which is what the accuracy report uses.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import shutil
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bundle import (
    ACTION_DIMS,
    MANIFEST_NAME,
    BundleError,
    bundle_id,
    load_manifest,
    sha256_file,
    verify_bundle,
)

log = logging.getLogger(__name__)

__all__ = [
    "ACCURACY_NAME",
    "DEFAULT_INT8_SCHEMES",
    "MODES",
    "SCHEMES",
    "Observations",
    "QuantizeError",
    "accuracy_report",
    "episode_observations",
    "quantize_bundle",
    "quantize_graph",
    "summarize_report",
]

MODES = ("int8", "fp16")
SCHEMES = ("static", "dynamic", "float")
DEFAULT_INT8_SCHEMES: dict[str, str] = {"vision": "static", "audio": "static", "fusion": "static"}
ACCURACY_NAME = "accuracy.json"
ACTION_UNITS = ("m", "m", "m", "rad", "rad", "rad")


class QuantizeError(RuntimeError):
    """Quantisation could not be done (bad arguments, no episodes); nothing was written."""


@dataclass
class Observations:
    """Model inputs built from episode files exactly as serving builds them."""

    images: np.ndarray  # (B, n_frames, 3, S, S) float32, 0..255
    spec: np.ndarray | None  # (B, 1, T, F) float32, normalised; None for vision_only
    actions: np.ndarray  # (B, 6) the recorded action at each observation's step (robot units)
    episodes: list[str]  # file names, in order

    def __len__(self) -> int:
        return int(self.images.shape[0])


def _episode_record(path: Path) -> dict[str, Any]:
    return {"name": path.name, "sha256": sha256_file(path), "bytes": path.stat().st_size}


def episode_observations(
    policy: Any, episodes: Sequence[str | Path], n: int, *, seed: int = 0
) -> Observations:
    """Up to ``n`` observations drawn evenly over ``episodes`` (random steps, seeded), built by
    ``policy`` (a :class:`ht_service.runtime.BundlePolicy`) from its manifest alone: the frames
    at its offsets (``frame_indices``), decoded and preprocessed as serving does, and the audio
    window ending at the current frame's time plus the episode's mic latency (as scoring does).
    """
    from ht_service.episodes import EpisodeReader
    from ht_service.frontend import spectrogram_batch
    from ht_service.runtime import frame_indices
    from ht_service.scoring import audio_end_row

    paths = [Path(p) for p in episodes]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise QuantizeError(f"episode files not found: {missing}")
    if not paths:
        raise QuantizeError("no episode files given")
    if n < 1:
        raise QuantizeError(f"the number of observations must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    per = max(1, math.ceil(n / len(paths)))
    images, specs, actions, names = [], [], [], []
    for path in paths:
        with EpisodeReader(path) as r:
            if r.n_steps == 0 or r.n_frames == 0:
                raise QuantizeError(f"episode {path.name} has no steps or no frames")
            steps = np.sort(rng.choice(r.n_steps, size=min(per, r.n_steps), replace=False))
            times = r.step_times_s[steps]
            cur, idx = frame_indices(
                r.frame_times_s, times, policy.frame_offsets, policy.camera_rate_hz
            )
            decoded: dict[int, np.ndarray] = {}
            for row in idx:
                for i in row:
                    if int(i) not in decoded:
                        decoded[int(i)] = policy.preprocess_frames([r.frame(int(i))])[0]
                images.append(np.stack([decoded[int(i)] for i in row]))
            if policy.uses_audio:
                if r.n_audio_samples == 0:
                    raise QuantizeError(f"episode {path.name} has no audio but the bundle needs it")
                fc = policy.frontend_config
                ends = np.array([audio_end_row(r, float(r.frame_times_s[c])) for c in cur])
                audio = r.audio_for_frontend(fc)
                specs.append(spectrogram_batch(audio, int(r.meta["audio_rate_hz"]), fc, ends))
            actions.append(np.asarray(r.actions, dtype=np.float64)[steps])
            names.append(path.name)
    keep = min(n, len(images))
    return Observations(
        images=np.stack(images[:keep]).astype(np.float32),
        spec=np.concatenate(specs)[:keep].astype(np.float32) if specs else None,
        actions=np.concatenate(actions)[:keep],
        episodes=names,
    )


class _Feeds:
    """``onnxruntime.quantization.CalibrationDataReader`` over arrays, in batches."""

    def __init__(self, arrays: Mapping[str, np.ndarray], batch: int) -> None:
        self.arrays = dict(arrays)
        self.batch = max(1, int(batch))
        self.n = int(next(iter(self.arrays.values())).shape[0])
        self._it: Iterator[dict[str, np.ndarray]] | None = None
        self.rewind()

    def _gen(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(0, self.n, self.batch):
            yield {k: np.ascontiguousarray(v[i : i + self.batch]) for k, v in self.arrays.items()}

    def get_next(self) -> dict[str, np.ndarray] | None:
        assert self._it is not None
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = self._gen()


def _calibration_reader(arrays: Mapping[str, np.ndarray], batch: int) -> Any:
    from onnxruntime.quantization import CalibrationDataReader

    class Reader(_Feeds, CalibrationDataReader):
        pass

    return Reader(arrays, batch)


def quantize_graph(
    src: str | Path,
    dst: str | Path,
    scheme: str,
    calibration: Mapping[str, np.ndarray] | None = None,
    *,
    batch: int = 8,
    work_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Quantise one ONNX graph with ``scheme`` (static / dynamic / float / fp16); returns a
    record of what was done. ``calibration`` (input name -> array, batch first) is required for
    ``static``."""
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quant_pre_process,
        quantize_dynamic,
        quantize_static,
    )

    src, dst = Path(src), Path(dst)
    if scheme == "float":
        shutil.copyfile(src, dst)
        return {"scheme": "float"}
    if scheme == "fp16":
        import onnx
        from onnxruntime.transformers.float16 import convert_float_to_float16

        model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True)
        onnx.save(model, str(dst))
        return {"scheme": "fp16", "tool": "onnxruntime.transformers.float16", "io": "float32"}
    if scheme not in ("static", "dynamic"):
        raise QuantizeError(f"scheme must be one of {(*SCHEMES, 'fp16')}, got {scheme!r}")
    with tempfile.TemporaryDirectory(prefix="ht-quant-", dir=work_dir) as tmp:
        pre = Path(tmp) / "pre.onnx"
        # shape inference and graph optimisation before quantisation, as ONNX Runtime advises
        # (fuses BatchNorm into Conv, so the quantised Conv carries the folded weights)
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=False)
        if scheme == "dynamic":
            quantize_dynamic(str(pre), str(dst), weight_type=QuantType.QInt8, per_channel=False)
            return {"scheme": "dynamic", "weights": "int8", "activations": "dynamic uint8"}
        if not calibration:
            raise QuantizeError(f"static quantisation of {src.name} needs calibration inputs")
        n = int(next(iter(calibration.values())).shape[0])
        quantize_static(
            str(pre),
            str(dst),
            _calibration_reader(calibration, batch),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            reduce_range=False,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
        )
    return {
        "scheme": "static",
        "format": "QDQ",
        "weights": "int8 per channel",
        "activations": "uint8",
        "calibration_method": "minmax",
        "calibration_inputs": n,
    }


def _stats(diff: np.ndarray, std: np.ndarray) -> dict[str, Any]:
    """Per-dimension error statistics of ``diff`` (rows, 6) in robot units and normalised."""
    robot = np.abs(diff)
    norm = robot / std
    return {
        "mae_norm": [float(v) for v in norm.mean(axis=0)],
        "rmse_norm": [float(v) for v in np.sqrt((norm**2).mean(axis=0))],
        "max_abs_norm": [float(v) for v in norm.max(axis=0)],
        "mae": [float(v) for v in robot.mean(axis=0)],
        "rmse": [float(v) for v in np.sqrt((robot**2).mean(axis=0))],
        "max_abs": [float(v) for v in robot.max(axis=0)],
    }


def _predict(policy: Any, obs: Observations) -> dict[str, np.ndarray]:
    """Embeddings and normalised actions (B, H, 6) of ``policy`` on ``obs``, one call per frame
    and per chunk as the server makes them. The batch matters for a dynamically quantised graph:
    it computes its activations' range over the whole batch of each call."""
    b, f = obs.images.shape[:2]
    fes, aes, acts = [], [], []
    for i in range(b):
        fe = np.concatenate([policy.embed_frames(obs.images[i, j][None]) for j in range(f)])
        ae = policy.embed_audio(obs.spec[i : i + 1]) if obs.spec is not None else None
        fes.append(fe)
        if ae is not None:
            aes.append(ae[0])
        acts.append(policy.head_normalized(fe[None], ae)[0])
    return {
        "frame_emb": np.stack(fes),
        "audio_emb": np.stack(aes) if aes else None,
        "actions_norm": np.stack(acts).astype(np.float64),
    }


def _rel_rmse(a: np.ndarray, b: np.ndarray) -> float:
    """RMS of (b - a) over the RMS of a."""
    return float(np.sqrt(np.mean((b - a) ** 2)) / max(1e-12, np.sqrt(np.mean(a**2))))


def accuracy_report(
    float_policy: Any, other_policy: Any, obs: Observations, *, label: str
) -> dict[str, Any]:
    """The actions of ``other_policy`` against ``float_policy`` on ``obs`` (every row of every
    chunk, and the first row alone, which is what a robot executes first), per dimension, and
    both bundles' first action against the recorded demonstration action."""
    std = float_policy.action_std.astype(np.float64)
    mean = float_policy.action_mean.astype(np.float64)
    ref = _predict(float_policy, obs)
    got = _predict(other_policy, obs)
    d = (got["actions_norm"] - ref["actions_norm"]) * std  # robot units
    h = d.shape[1]
    first_ref = ref["actions_norm"][:, 0] * std + mean
    first_got = got["actions_norm"][:, 0] * std + mean
    report: dict[str, Any] = {
        "compared": f"{label} vs float32",
        "dims": list(ACTION_DIMS),
        "units": list(ACTION_UNITS),
        "observations": len(obs),
        "rows": int(d.shape[0] * h),
        "episodes": list(obs.episodes),
        "action_std": [float(v) for v in std],
        "all_rows": _stats(d.reshape(-1, 6), std),
        "first_row": _stats(d[:, 0], std),
        "vs_demonstrations_first_row": {
            "float32": _stats(first_ref - obs.actions, std),
            label: _stats(first_got - obs.actions, std),
        },
        "embeddings_rel_rmse": {
            "vision": _rel_rmse(ref["frame_emb"], got["frame_emb"]),
        },
    }
    if ref["audio_emb"] is not None:
        report["embeddings_rel_rmse"]["audio"] = _rel_rmse(ref["audio_emb"], got["audio_emb"])
    a = report["all_rows"]
    report["summary"] = {
        "max_mae_norm": max(a["mae_norm"]),
        "max_abs_norm": max(a["max_abs_norm"]),
        "float32_demo_mae_norm": float(
            np.mean(report["vs_demonstrations_first_row"]["float32"]["mae_norm"])
        ),
        f"{label}_demo_mae_norm": float(
            np.mean(report["vs_demonstrations_first_row"][label]["mae_norm"])
        ),
    }
    return report


def _split_episodes(
    calibration: Sequence[Path], evaluation: Sequence[Path]
) -> tuple[list[Path], list[Path]]:
    cal, ev = list(calibration), list(evaluation)
    if not ev:
        if len(cal) < 2:
            raise QuantizeError(
                "the accuracy report needs held-out episodes: give eval_episodes "
                "(--eval-episodes), or at least 2 calibration episodes (a quarter are then "
                "held out for the report)"
            )
        k = max(1, len(cal) // 4)
        cal, ev = cal[:-k], cal[-k:]
    overlap = {p.resolve() for p in cal} & {p.resolve() for p in ev}
    if overlap:
        raise QuantizeError(
            f"episodes {sorted(p.name for p in overlap)} are in both the calibration and the "
            "held-out set"
        )
    return cal, ev


def quantize_bundle(
    bundle_dir: str | Path,
    out_dir: str | Path,
    *,
    mode: str = "int8",
    calibration_episodes: Sequence[str | Path] = (),
    eval_episodes: Sequence[str | Path] = (),
    schemes: Mapping[str, str] | None = None,
    n_calibration: int = 64,
    n_eval: int = 64,
    seed: int = 0,
    overwrite: bool = False,
    threads: int | None = None,
) -> Path:
    """Write a reduced-precision copy of the float bundle ``bundle_dir`` to ``out_dir``.

    ``mode`` ``int8``: each graph quantised with its scheme (``schemes``, default
    :data:`DEFAULT_INT8_SCHEMES`), static ones calibrated on ``n_calibration`` observations from
    ``calibration_episodes``. ``fp16``: every graph converted to float16 (I/O stay float32).
    ``eval_episodes`` (default: the last quarter of ``calibration_episodes``, which are then not
    used for calibration) give the accuracy report written to ``<out>/accuracy.json``. The
    bundle is assembled next to ``out_dir`` and moved into place only after it verifies.
    """
    from ht_service.export import _replace_dir
    from ht_service.runtime import BundlePolicy

    if mode not in MODES:
        raise QuantizeError(f"mode must be one of {MODES}, got {mode!r}")
    src = Path(bundle_dir)
    out = Path(out_dir)
    try:
        manifest = load_manifest(src)
    except BundleError as exc:
        raise QuantizeError(str(exc)) from None
    precision = (manifest.get("precision") or {}).get("mode", "float32")
    if precision != "float32":
        raise QuantizeError(
            f"bundle {src} is already {precision}; quantise the float32 bundle it came from"
        )
    if out.exists() and not overwrite:
        raise QuantizeError(f"{out} exists; pass overwrite=True (--force) to replace it")
    if out.resolve() == src.resolve():
        raise QuantizeError("the quantised bundle must go to another folder than its source")
    roles = [r for r in ("vision", "audio", "fusion") if r in manifest["graphs"]]
    if mode == "int8":
        chosen = dict(DEFAULT_INT8_SCHEMES)
        for role, scheme in (schemes or {}).items():
            if role not in DEFAULT_INT8_SCHEMES:
                raise QuantizeError(f"schemes: unknown graph {role!r} (vision, audio, fusion)")
            if scheme not in SCHEMES:
                raise QuantizeError(f"schemes[{role!r}] must be one of {SCHEMES}, got {scheme!r}")
            chosen[role] = scheme
        chosen = {r: chosen[r] for r in roles}
    else:
        if schemes:
            raise QuantizeError("schemes apply to int8 only; fp16 converts every graph")
        chosen = dict.fromkeys(roles, "fp16")
    cal_paths, eval_paths = _split_episodes(
        [Path(p) for p in calibration_episodes], [Path(p) for p in eval_episodes]
    )
    needs_calibration = any(s == "static" for s in chosen.values())
    if needs_calibration and not cal_paths:
        raise QuantizeError("static int8 quantisation needs calibration episodes")

    float_policy = BundlePolicy(src, threads=threads)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        t0 = time.perf_counter()
        calib: dict[str, dict[str, np.ndarray]] = {}
        cal_obs = None
        if needs_calibration:
            cal_obs = episode_observations(float_policy, cal_paths, n_calibration, seed=seed)
            emb = _predict(float_policy, cal_obs) if chosen.get("fusion") == "static" else None
            calib["vision"] = {"images": cal_obs.images.reshape(-1, *cal_obs.images.shape[2:])}
            if cal_obs.spec is not None:
                calib["audio"] = {"spec": cal_obs.spec}
            if emb is not None:
                calib["fusion"] = {"frame_emb": emb["frame_emb"].astype(np.float32)}
                if emb["audio_emb"] is not None:
                    calib["fusion"]["audio_emb"] = emb["audio_emb"].astype(np.float32)
        records: dict[str, Any] = {}
        for role in roles:
            g = manifest["graphs"][role]
            records[role] = quantize_graph(
                src / g["file"], tmp / g["file"], chosen[role], calib.get(role), work_dir=tmp
            )
        for name in manifest["files"]:
            if not (tmp / name).exists():  # files that are not graphs (e.g. a report) are
                shutil.copyfile(src / name, tmp / name)  # copied as they are
        quant_s = time.perf_counter() - t0

        new = json.loads(json.dumps(manifest))
        new["created_unix_s"] = time.time()
        new["files"] = {
            name: {"sha256": sha256_file(tmp / name), "bytes": (tmp / name).stat().st_size}
            for name in manifest["files"]
            if name != ACCURACY_NAME
        }
        import onnxruntime as ort

        new["precision"] = {
            "mode": mode,
            "graphs": records,
            "source_bundle_id": bundle_id(src),
            "calibration": (
                {
                    "episodes": [_episode_record(p) for p in cal_paths],
                    "observations": len(cal_obs),
                    "seed": seed,
                }
                if cal_obs is not None
                else None
            ),
            "eval_episodes": [_episode_record(p) for p in eval_paths],
            "onnxruntime_version": ort.__version__,
            "quantize_s": round(quant_s, 2),
            "report": ACCURACY_NAME,
        }
        (tmp / MANIFEST_NAME).write_text(json.dumps(new, indent=2, sort_keys=True) + "\n")
        q_policy = BundlePolicy(tmp, threads=threads)
        eval_obs = episode_observations(float_policy, eval_paths, n_eval, seed=seed + 1)
        report = accuracy_report(float_policy, q_policy, eval_obs, label=mode)
        report["precision"] = {"mode": mode, "graphs": chosen}
        report["source_bundle_id"] = new["precision"]["source_bundle_id"]
        del q_policy
        (tmp / ACCURACY_NAME).write_text(json.dumps(report, indent=2) + "\n")
        new["files"][ACCURACY_NAME] = {
            "sha256": sha256_file(tmp / ACCURACY_NAME),
            "bytes": (tmp / ACCURACY_NAME).stat().st_size,
        }
        new["precision"]["accuracy_summary"] = report["summary"]
        (tmp / MANIFEST_NAME).write_text(json.dumps(new, indent=2, sort_keys=True) + "\n")
        for extra in tmp.iterdir():  # quantisation's scratch files
            if extra.name != MANIFEST_NAME and extra.name not in new["files"]:
                if extra.is_dir():
                    shutil.rmtree(extra, ignore_errors=True)
                else:
                    extra.unlink()
        check = verify_bundle(tmp, check_graphs=True)
        if not check.ok:
            raise QuantizeError(f"the {mode} bundle does not verify: {check.problems}")
        _replace_dir(tmp, out)
        log.info("%s bundle written to %s", mode, out)
        return out
    except BaseException:
        with contextlib.suppress(OSError):
            shutil.rmtree(tmp, ignore_errors=True)
        raise


def summarize_report(report: Mapping[str, Any]) -> str:
    """A few lines for the command line: the error per dimension against the float bundle (mean
    and max over every chunk row, normalised and in robot units) and the error against the
    demonstrations of both bundles."""
    label = report["precision"]["mode"]
    a = report["all_rows"]
    lines = [
        f"{label} vs float32 on {report['observations']} held-out observations "
        f"({report['rows']} action rows, episodes {', '.join(report['episodes'])}):",
        "  dim      mean|d|/std  max|d|/std   mean|d|      max|d|",
    ]
    for i, (dim, unit) in enumerate(zip(report["dims"], report["units"], strict=True)):
        lines.append(
            f"  {dim:<7} {a['mae_norm'][i]:11.4f} {a['max_abs_norm'][i]:11.4f} "
            f"{a['mae'][i]:10.2e} {unit:<3} {a['max_abs'][i]:9.2e} {unit}"
        )
    s = report["summary"]
    lines.append(
        f"  first action vs the demonstrations, mean |err|/std over dims: float32 "
        f"{s['float32_demo_mae_norm']:.4f}, {label} {s[f'{label}_demo_mae_norm']:.4f}"
    )
    return "\n".join(lines)
