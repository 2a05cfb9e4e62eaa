"""Export a trained run to an ONNX bundle (torch), checked against torch before it is written.

The network is split into three graphs (vision encoder, audio encoder, fusion head) with a
dynamic batch dimension, so a server can cache per-frame vision embeddings. Export refuses to
produce a bundle unless ONNX Runtime reproduces torch's actions to ``tol`` (max abs, normalised
and robot units) on real inputs (frames and audio from episode files through the serving
preprocessing) and on random inputs. The bundle is assembled in a temporary folder next to the
destination and renamed into place only after it verifies, so a failed export leaves nothing.
See docs/bundle.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bundle import (
    ACTION_DIMS,
    BUNDLE_FORMAT,
    MANIFEST_NAME,
    SCHEMA_VERSION,
    sha256_file,
    verify_bundle,
)
from ht_service.policy.provenance import manifest_weights

log = logging.getLogger(__name__)

__all__ = [
    "ExportCheck",
    "ExportError",
    "export_bundle",
    "export_run",
    "run_episodes",
    "run_split",
]

DEFAULT_TOL = 1e-4
OPSET = 17


class ExportError(RuntimeError):
    """The export failed or ONNX Runtime did not reproduce torch; no bundle was written."""


@dataclass
class ExportCheck:
    """Max abs differences ORT vs torch, per input kind."""

    tol: float
    cases: list[dict[str, Any]] = field(default_factory=list)

    @property
    def max_abs_norm(self) -> float:
        return max((c["max_abs_norm"] for c in self.cases), default=0.0)

    @property
    def max_abs_robot(self) -> float:
        return max((c["max_abs_robot"] for c in self.cases), default=0.0)

    @property
    def ok(self) -> bool:
        return bool(self.cases) and max(self.max_abs_norm, self.max_abs_robot) <= self.tol

    def to_dict(self) -> dict[str, Any]:
        return {
            "tol": self.tol,
            "ok": self.ok,
            "max_abs_actions_norm": self.max_abs_norm,
            "max_abs_actions_robot": self.max_abs_robot,
            "cases": self.cases,
        }


def _torch():
    import torch

    return torch


def _export_module(module: Any, args: tuple, path: Path, inputs: list[str], outputs: list[str]):
    """torch.onnx.export with a dynamic batch dimension on every input and output."""
    torch = _torch()
    dyn = {name: {0: "batch"} for name in inputs + outputs}
    common = dict(input_names=inputs, output_names=outputs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(
                module,
                args,
                str(path),
                **common,
                dynamic_axes=dyn,
                opset_version=OPSET,
                do_constant_folding=True,
                dynamo=False,
            )
            return "torchscript"
        except TypeError:  # a torch without the legacy exporter switch
            batch = torch.export.Dim("batch", min=1, max=4096)
            torch.onnx.export(
                module,
                args,
                str(path),
                **common,
                dynamic_shapes=tuple({0: batch} for _ in args),
                dynamo=True,
                external_data=False,
            )
            return "dynamo"


def _frontend_config(cfg: Any, norm: Any) -> Any:
    from ht_service.frontend import FrontendConfig

    if getattr(norm, "frontend", None):
        return FrontendConfig.from_dict(norm.frontend)
    fc = FrontendConfig.preset(cfg.audio_preset)
    if getattr(norm, "audio_mean", None) is not None:
        fc = fc.with_normalization(norm.audio_mean, norm.audio_std)
    return fc


def _real_inputs(
    episodes: Sequence[Path], cfg: Any, fc: Any, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """Observations from episode files through the serving preprocessing (images, spec)."""
    from ht_service.episodes import EpisodeReader
    from ht_service.frontend import spectrogram_batch
    from ht_service.imaging import preprocess
    from ht_service.runtime import frame_indices
    from ht_service.scoring import audio_end_row

    rng = np.random.default_rng(seed)
    images, specs = [], []
    per = max(1, n // max(1, len(episodes)))
    for path in episodes:
        with EpisodeReader(path) as r:
            steps = np.sort(rng.choice(r.n_steps, size=min(per, r.n_steps), replace=False))
            times = r.step_times_s[steps]
            cur, idx = frame_indices(r.frame_times_s, times, cfg.frame_offsets, cfg.frame_rate_hz)
            for row in idx:
                images.append(np.stack([preprocess(r.frame(int(i)), cfg.image) for i in row]))
            if cfg.has_audio:
                ends = np.array([audio_end_row(r, float(r.frame_times_s[c])) for c in cur])
                audio = r.audio_for_frontend(fc)
                specs.append(spectrogram_batch(audio, r.meta["audio_rate_hz"], fc, ends))
        if len(images) >= n:
            break
    if not images:
        raise ExportError("no real inputs could be read from the episodes given for the check")
    imgs = np.stack(images[:n]).astype(np.float32)
    spec = np.concatenate(specs)[: len(imgs)].astype(np.float32) if specs else None
    return imgs, spec


def _random_inputs(cfg: Any, fc: Any, n: int, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    rng = np.random.default_rng(seed)
    s = cfg.image.crop
    imgs = rng.uniform(0, 255, size=(n, len(cfg.frame_offsets), 3, s, s)).astype(np.float32)
    spec = None
    if cfg.has_audio:
        spec = rng.normal(0, 1, size=(n, 1, fc.n_frames, fc.n_bins)).astype(np.float32)
    return imgs, spec


def _compare(
    net: Any, sessions: dict[str, Any], imgs: np.ndarray, spec: np.ndarray | None, std, mean
) -> dict[str, Any]:
    torch = _torch()
    with torch.no_grad():
        ref = net(torch.from_numpy(imgs), None if spec is None else torch.from_numpy(spec))
        ref = ref.numpy().astype(np.float64)
    b, f = imgs.shape[:2]
    fe = sessions["vision"].run(None, {"images": imgs.reshape(b * f, *imgs.shape[2:])})[0]
    fe = fe.reshape(b, f, -1)
    feeds = {"frame_emb": fe}
    if spec is not None:
        feeds["audio_emb"] = sessions["audio"].run(None, {"spec": spec})[0]
    got = sessions["fusion"].run(None, feeds)[0].astype(np.float64)
    d_norm = float(np.max(np.abs(got - ref)))
    d_robot = float(np.max(np.abs((got - ref) * std)))
    return {
        "batch": int(b),
        "max_abs_norm": d_norm,
        "max_abs_robot": d_robot,
        "ref_abs_max": float(np.max(np.abs(ref))),
    }


def _read_training_record(run_dir: Path | None, extra: dict[str, Any] | None) -> dict[str, Any]:
    rec: dict[str, Any] = {}
    if run_dir is not None:
        rec["run"] = run_dir.name
        cfg_path = run_dir / "config.json"
        if cfg_path.is_file():
            with contextlib.suppress(json.JSONDecodeError, OSError):
                rec["config"] = json.loads(cfg_path.read_text())
        record = run_dir / "training.json"
        if record.is_file():
            with contextlib.suppress(json.JSONDecodeError, OSError):
                rec["record"] = json.loads(record.read_text())
        metrics = run_dir / "metrics.jsonl"
        if metrics.is_file():
            rows = []
            for line in metrics.read_text().splitlines():
                with contextlib.suppress(json.JSONDecodeError):
                    rows.append(json.loads(line))
            rec["epochs_run"] = len(rows)
            if rows:
                rec["last_epoch"] = rows[-1]
                vals = [r for r in rows if isinstance(r.get("val_loss"), (int, float))]
                if vals:
                    best = min(vals, key=lambda r: r["val_loss"])
                    rec["best_epoch"] = best
    if extra:
        rec.update(extra)
    return rec


def export_bundle(
    net: Any,
    cfg: Any,
    norm: Any,
    out_dir: str | Path,
    *,
    check_episodes: Sequence[str | Path] = (),
    training: dict[str, Any] | None = None,
    run_dir: str | Path | None = None,
    tol: float = DEFAULT_TOL,
    n_check: int = 8,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Export ``net`` (a PolicyNet) to a bundle folder ``out_dir``; returns its path.

    Raises :class:`ExportError` (and writes nothing) when ONNX Runtime differs from torch by
    more than ``tol`` or when the bundle does not verify.
    """
    torch = _torch()
    import onnxruntime as ort

    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise ExportError(f"{out} exists; pass overwrite=True (--force) to replace it")
    net = net.eval()
    fc = _frontend_config(cfg, norm)
    has_audio = bool(cfg.has_audio)
    std = np.asarray(norm.action_std, dtype=np.float64)
    mean = np.asarray(norm.action_mean, dtype=np.float64)
    if std.shape != (6,) or mean.shape != (6,):
        raise ExportError(f"action normalisation must have 6 values, got {std.shape}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        s = cfg.image.crop
        n_frames = len(cfg.frame_offsets)
        vision_dim = int(cfg.vision_dim)
        with torch.no_grad():
            probe = net.vision_encoder(torch.zeros(2, 3, s, s))
            vision_dim = int(probe.shape[1])
            audio_dim = None
            if has_audio:
                aprobe = net.audio_encoder(torch.zeros(2, 1, fc.n_frames, fc.n_bins))
                audio_dim = int(aprobe.shape[1])
        exporter = _export_module(
            net.vision_encoder, (torch.zeros(2, 3, s, s),), tmp / "vision.onnx",
            ["images"], ["frame_emb"],
        )  # fmt: skip
        graphs: dict[str, Any] = {
            "vision": {
                "file": "vision.onnx",
                "inputs": [{"name": "images", "dtype": "float32", "shape": ["N", 3, s, s]}],
                "outputs": [{"name": "frame_emb", "dtype": "float32", "shape": ["N", vision_dim]}],
            }
        }
        if has_audio:
            _export_module(
                net.audio_encoder, (torch.zeros(2, 1, fc.n_frames, fc.n_bins),),
                tmp / "audio.onnx", ["spec"], ["audio_emb"],
            )  # fmt: skip
            graphs["audio"] = {
                "file": "audio.onnx",
                "inputs": [
                    {
                        "name": "spec",
                        "dtype": "float32",
                        "shape": ["N", 1, int(fc.n_frames), int(fc.n_bins)],
                    }
                ],
                "outputs": [{"name": "audio_emb", "dtype": "float32", "shape": ["N", audio_dim]}],
            }
            fusion_args: tuple = (torch.zeros(2, n_frames, vision_dim), torch.zeros(2, audio_dim))
            fusion_in = ["frame_emb", "audio_emb"]
        else:
            fusion_args = (torch.zeros(2, n_frames, vision_dim),)
            fusion_in = ["frame_emb"]
        _export_module(
            net.fusion_head, fusion_args, tmp / "fusion.onnx", fusion_in, ["actions_norm"]
        )
        h = int(cfg.horizon)
        fusion_inputs = [
            {"name": "frame_emb", "dtype": "float32", "shape": ["B", n_frames, vision_dim]}
        ]
        if has_audio:
            fusion_inputs.append(
                {"name": "audio_emb", "dtype": "float32", "shape": ["B", audio_dim]}
            )
        graphs["fusion"] = {
            "file": "fusion.onnx",
            "inputs": fusion_inputs,
            "outputs": [{"name": "actions_norm", "dtype": "float32", "shape": ["B", h, 6]}],
        }

        # -- ORT vs torch ----------------------------------------------------------------
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        sessions = {
            role: ort.InferenceSession(
                str(tmp / g["file"]), sess_options=opts, providers=["CPUExecutionProvider"]
            )
            for role, g in graphs.items()
        }
        check = ExportCheck(tol=tol)
        cases: list[tuple[str, np.ndarray, np.ndarray | None]] = []
        if check_episodes:
            imgs, spec = _real_inputs([Path(p) for p in check_episodes], cfg, fc, n_check, seed)
            cases.append(("real", imgs, spec))
        imgs, spec = _random_inputs(cfg, fc, n_check, seed + 1)
        cases.append(("random", imgs, spec))
        imgs1, spec1 = _random_inputs(cfg, fc, 1, seed + 2)
        cases.append(("random_batch1", imgs1, spec1))
        for kind, imgs, spec in cases:
            c = _compare(net, sessions, imgs, spec, std, mean)
            c["inputs"] = kind
            check.cases.append(c)
        del sessions
        if not check.ok:
            raise ExportError(
                f"ONNX Runtime does not reproduce torch: max abs action difference "
                f"{check.max_abs_norm:.3g} (normalised) / {check.max_abs_robot:.3g} (robot units) "
                f"exceeds {tol:g}; no bundle written. Cases: {check.cases}"
            )
        if not any(c["inputs"] == "real" for c in check.cases):
            log.warning("export check ran on random inputs only (no episodes given)")

        # -- manifest ----------------------------------------------------------------------
        files = {}
        for g in graphs.values():
            p = tmp / g["file"]
            files[g["file"]] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        audio_norm = None
        if has_audio and getattr(norm, "audio_mean", None) is not None:
            audio_norm = {
                "mean": [float(x) for x in np.asarray(norm.audio_mean).ravel()],
                "std": [float(x) for x in np.asarray(norm.audio_std).ravel()],
                "note": "already applied inside the frontend config (norm_mean / norm_std)",
            }
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "format": BUNDLE_FORMAT,
            "created_unix_s": time.time(),
            "variant": cfg.variant,
            "model_config": cfg.to_dict(),
            "frontend": fc.to_dict(),
            "image": cfg.image.to_dict(),
            "frame_offsets": [int(o) for o in cfg.frame_offsets],
            "horizon": h,
            "default_h": int(cfg.default_h),
            "control_rate_hz": float(cfg.control_rate_hz),
            "camera_rate_hz": float(cfg.frame_rate_hz),
            "vision_dim": vision_dim,
            "audio_dim": audio_dim,
            "action_dims": list(ACTION_DIMS),
            "action_normalization": {
                "mean": [float(x) for x in mean],
                "std": [float(x) for x in std],
                "convention": "robot = normalised * std + mean",
            },
            "audio_normalization": audio_norm,
            "training": _read_training_record(
                Path(run_dir) if run_dir is not None else None, training
            ),
            "export": {
                "torch_version": torch.__version__,
                "onnxruntime_version": ort.__version__,
                "opset": OPSET,
                "exporter": exporter,
                "check": check.to_dict(),
            },
            "files": files,
            "graphs": graphs,
        }
        # where each encoder's weights came from (the run's record; docs/training.md)
        manifest["weights"] = manifest_weights(manifest)
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        report = verify_bundle(tmp, check_graphs=True)
        if not report.ok:
            raise ExportError(f"the exported bundle does not verify: {report.problems}")
        _replace_dir(tmp, out)
        log.info("bundle written to %s (check max abs %.2g)", out, check.max_abs_norm)
        return out
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _replace_dir(src: Path, dst: Path) -> None:
    """Move ``src`` to ``dst``; an existing ``dst`` is swapped out first, then removed."""
    old = None
    if dst.exists():
        old = dst.with_name(f".{dst.name}.old-{os.getpid()}-{int(time.time() * 1e3)}")
        os.replace(dst, old)
    os.replace(src, dst)
    with contextlib.suppress(OSError):
        os.chmod(dst, 0o755)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def export_run(
    run_dir: str | Path,
    out_dir: str | Path,
    *,
    check_episodes: Sequence[str | Path] = (),
    tol: float = DEFAULT_TOL,
    overwrite: bool = False,
    random_only: bool = False,
) -> Path:
    """``ht export``: load a run folder (``ht_service.policy.load_run``) and export it.

    The check on real inputs uses ``check_episodes``, else the run's own validation episodes.
    """
    from ht_service.policy import load_run

    run = Path(run_dir)
    if not run.is_dir():
        raise ExportError(f"run folder {run} does not exist")
    net, cfg, norm = load_run(run)
    episodes = list(check_episodes) or run_episodes(run)
    if not episodes and not random_only:
        raise ExportError(
            "no episode files for the ORT-vs-torch check on real inputs: the run's config.json "
            "names none that exist; pass check_episodes (--check-episodes), or random_only "
            "(--random-only) to check on random inputs alone"
        )
    return export_bundle(
        net, cfg, norm, out_dir, check_episodes=episodes, run_dir=run, tol=tol,
        overwrite=overwrite,
    )  # fmt: skip


def run_episodes(run: Path, limit: int = 4) -> list[Path]:
    """The run's own validation episodes (else training episodes), if they still exist."""
    try:
        cfg = json.loads((run / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return []
    folder = cfg.get("episodes")
    split = cfg.get("split") or {}
    if not isinstance(folder, str):
        return []
    names = list(split.get("val") or []) + list(split.get("train") or [])
    found = [Path(folder) / n for n in names if isinstance(n, str) and (Path(folder) / n).is_file()]
    return found[:limit]


def run_split(run: str | Path) -> tuple[list[Path], list[Path]]:
    """The run's (training, validation) episode files that still exist, from its config.json:
    ``ht export --quantize`` calibrates on the first and reports accuracy on the second."""
    try:
        cfg = json.loads((Path(run) / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return [], []
    folder = cfg.get("episodes")
    split = cfg.get("split") or {}
    if not isinstance(folder, str):
        return [], []

    def found(names: Any) -> list[Path]:
        out = [Path(folder) / n for n in names or [] if isinstance(n, str)]
        return [p for p in out if p.is_file()]

    return found(split.get("train")), found(split.get("val"))
