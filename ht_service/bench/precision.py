"""``python -m ht_service.bench precision [--json]``: the cost of one encoder call in each
precision, side by side in one process.

For each graph of the bundle (vision = one camera frame through ResNet-18, audio = one
spectrogram window through the audio CNN, fusion = one chunk through the transformer head) it
times, at batch 1 as the server calls them and alternately (A B C A B C ...) so a change in the
machine's load hits all alike: the float32 graph, int8 with static QDQ quantisation (calibrated
on episodes), int8 with dynamic quantisation, and fp16; and the output error of each against
float32 on real inputs (relative RMS). It prints the ratios float32 / variant.

The model is ``ModelConfig.paper()`` (``--model tiny`` for a quick check) with random weights
(speed does not depend on the values; the committed accuracy report in docs/serving.md comes
from a trained model), exported once to a cache folder, or ``--bundle`` for your own float32
bundle. ``--device cuda`` runs the variants on the GPU (the gpu extra) beside float32 on the CPU.
:func:`encoder_call_times` is the part another benchmark can call.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bench.timing import time_interleaved

__all__ = ["build_bench_bundle", "encoder_call_times", "main"]

VARIANTS = ("float32", "int8_static", "int8_dynamic", "fp16")


def build_bench_bundle(cache: Path, model: str = "paper") -> tuple[Path, list[Path]]:
    """A float32 bundle of ``ModelConfig.<model>()`` with random weights and a few synthetic
    episodes for calibration, made once in ``cache``."""
    from ht_service.synthetic import write_synthetic_dataset

    eps_dir = cache / "episodes"
    episodes = sorted(eps_dir.glob("*.h5")) or write_synthetic_dataset(eps_dir, 4, seed=0)
    out = cache / f"{model}_bundle"
    if (out / "manifest.json").is_file():
        return out, episodes
    import torch

    from ht_service.export import export_bundle
    from ht_service.frontend import FrontendConfig
    from ht_service.policy import ModelConfig, Normalization, PolicyNet

    torch.manual_seed(0)
    cfg = ModelConfig.named(model)
    net = PolicyNet(cfg).eval()
    rng = np.random.default_rng(0)
    fc = FrontendConfig.preset(cfg.audio_preset)
    mean, std = rng.normal(-30, 5, fc.n_bins), rng.uniform(5, 15, fc.n_bins)
    fc = fc.with_normalization(mean, std)
    norm = Normalization(
        action_mean=np.zeros(6), action_std=np.full(6, 0.01), audio_mean=mean, audio_std=std,
        frontend=fc.to_dict(),
    )  # fmt: skip
    export_bundle(
        net, cfg, norm, out, check_episodes=episodes[:1], n_check=2, overwrite=True,
        training={"bench": "random weights"},
    )  # fmt: skip
    return out, episodes


def _variants(
    bundle: Path, episodes: list[Path], work: Path, n_cal: int, seed: int = 0
) -> tuple[dict[str, dict[str, Path]], dict[str, dict[str, np.ndarray]], Any]:
    """Every graph of ``bundle`` in each variant (files under ``work``), and real inputs."""
    from ht_service.bundle import load_manifest
    from ht_service.quantize import _predict, episode_observations, quantize_graph
    from ht_service.runtime import BundlePolicy

    manifest = load_manifest(bundle)
    policy = BundlePolicy(bundle, threads=1)
    obs = episode_observations(policy, episodes, n_cal, seed=seed)
    emb = _predict(policy, obs)
    inputs: dict[str, dict[str, np.ndarray]] = {
        "vision": {"images": obs.images.reshape(-1, *obs.images.shape[2:])},
        "fusion": {"frame_emb": emb["frame_emb"].astype(np.float32)},
    }
    if obs.spec is not None:
        inputs["audio"] = {"spec": obs.spec}
        inputs["fusion"]["audio_emb"] = emb["audio_emb"].astype(np.float32)
    files: dict[str, dict[str, Path]] = {}
    for role in ("vision", "audio", "fusion"):
        if role not in manifest["graphs"] or role not in inputs:
            continue
        src = bundle / manifest["graphs"][role]["file"]
        files[role] = {"float32": src}
        for variant, scheme in (("int8_static", "static"), ("int8_dynamic", "dynamic"),
                                ("fp16", "fp16")):  # fmt: skip
            dst = work / f"{role}-{variant}.onnx"
            if not dst.is_file():
                quantize_graph(src, dst, scheme, inputs[role], work_dir=work)
            files[role][variant] = dst
    return files, inputs, obs


def encoder_call_times(
    files: dict[str, dict[str, Path]],
    inputs: dict[str, dict[str, np.ndarray]],
    *,
    threads: int,
    reps: int = 30,
    device: str = "cpu",
) -> dict[str, Any]:
    """Milliseconds per call at batch 1 for each graph role and variant (``files[role][variant]``
    -> ONNX file), run alternately, with the server's session options; and each variant's output
    error against float32 on ``inputs`` (relative RMS over the inputs given). With ``device``
    other than cpu, float32 is also timed on the CPU as ``float32_cpu``."""
    from ht_service.runtime import _session, execution_providers

    providers = execution_providers(device)
    out: dict[str, Any] = {"threads": threads, "device": device, "reps": reps, "graphs": {}}
    for role, variants in files.items():
        sessions = {v: _session(p, threads, providers) for v, p in variants.items()}
        if device != "cpu":
            sessions["float32_cpu"] = _session(variants["float32"], threads)
        feeds_all = inputs[role]
        one = {k: np.ascontiguousarray(v[:1]) for k, v in feeds_all.items()}

        def call(sess: Any, feeds: dict[str, np.ndarray] = one) -> Any:
            return sess.run(None, feeds)

        candidates = {v: (lambda s=s: call(s)) for v, s in sessions.items()}
        times = time_interleaved(candidates, reps, warmup=3)
        ref = np.concatenate(
            [sessions["float32"].run(None, {k: v[i : i + 1] for k, v in feeds_all.items()})[0]
             for i in range(len(next(iter(feeds_all.values()))))]
        )  # fmt: skip
        res: dict[str, Any] = {}
        for v, sess in sessions.items():
            got = np.concatenate(
                [sess.run(None, {k: a[i : i + 1] for k, a in feeds_all.items()})[0]
                 for i in range(len(ref))]
            )  # fmt: skip
            err = float(np.sqrt(np.mean((got - ref) ** 2)) / max(1e-12, np.sqrt(np.mean(ref**2))))
            res[v] = {
                "median_ms": float(np.median(times[v])),
                "min_ms": float(np.min(times[v])),
                "p90_ms": float(np.percentile(times[v], 90)),
                "rel_rms_error_vs_float32": err,
                "bytes": int(Path(variants.get(v, variants["float32"])).stat().st_size),
            }
        base = res["float32_cpu" if "float32_cpu" in res else "float32"]
        for v in res:
            res[v]["speedup_median"] = base["median_ms"] / res[v]["median_ms"]
            res[v]["speedup_min"] = base["min_ms"] / res[v]["min_ms"]
        out["graphs"][role] = res
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ht_service.bench precision", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--model", choices=("paper", "tiny"), default="paper")
    parser.add_argument("--bundle", help="a float32 bundle instead of the random-weight one")
    parser.add_argument("--episodes", nargs="*", help="calibration episodes (default: synthetic)")
    parser.add_argument("--threads", type=int, default=None, help="ONNX Runtime threads")
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--calibration", type=int, default=16, help="calibration observations")
    parser.add_argument("--device", default="cpu", help="cpu | cuda[:N] | tensorrt[:N]")
    parser.add_argument("--cache", default=None, help="folder for the bundle and variants")
    args = parser.parse_args(argv)

    from ht_service.runtime import default_threads

    threads = args.threads or default_threads()
    cache = Path(args.cache or Path(tempfile.gettempdir()) / "ht-bench-precision")
    cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.bundle:
        bundle = Path(args.bundle)
        episodes = [Path(p) for p in args.episodes or []]
        if not episodes:
            parser.error("--bundle needs --episodes for calibration and the error check")
        work = cache / f"variants-{bundle.resolve().name}"
    else:
        bundle, synthetic = build_bench_bundle(cache, args.model)
        episodes = [Path(p) for p in args.episodes] if args.episodes else synthetic
        work = cache / f"variants-{args.model}"
    work.mkdir(parents=True, exist_ok=True)
    files, inputs, _obs = _variants(bundle, episodes, work, args.calibration)
    prep_s = time.perf_counter() - t0
    result = encoder_call_times(files, inputs, threads=threads, reps=args.reps, device=args.device)
    result.update(
        {
            "bundle": str(bundle),
            "model": args.model if not args.bundle else "given",
            "cpu_count": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0],
            "prepare_s": round(prep_s, 1),
        }
    )
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"per call at batch 1, {threads} thread(s), device {args.device}, {args.reps} reps "
        f"interleaved; load average {result['load_average_1min']:.2f}"
    )
    for role, res in result["graphs"].items():
        print(f"  {role}:")
        for v, r in res.items():
            print(
                f"    {v:<13} median {r['median_ms']:7.2f} ms  min {r['min_ms']:7.2f} ms  "
                f"x{r['speedup_median']:.2f} (min x{r['speedup_min']:.2f})  "
                f"rel. error {r['rel_rms_error_vs_float32']:.4f}  {r['bytes'] / 1e6:.1f} MB"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
