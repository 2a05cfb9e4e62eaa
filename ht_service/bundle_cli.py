"""``ht export``, ``ht bundle verify|quantize|build-default``, ``ht score``.

Handlers import their heavy modules lazily, so ``ht --help`` never imports torch.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["build_default_bundle", "register"]

# How `ht bundle build-default` makes ht_service/data/default_bundle (reproducible: fixed seeds).
DEFAULT_EPISODES = 12
DEFAULT_EPOCHS = 6
DEFAULT_SEED = 0


def _episode_paths(items: list[str]) -> list[Path]:
    """Files as given; folders expand to their ``*.h5`` episodes (sorted)."""
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            out.extend(sorted(q for q in p.glob("*.h5") if q.is_file()))
        else:
            out.append(p)
    return out


def _cmd_export(args: argparse.Namespace) -> int:
    from ht_service.export import ExportError, export_run

    try:
        out = export_run(
            args.run,
            args.out,
            check_episodes=_episode_paths(args.check_episodes or []),
            tol=args.tol,
            overwrite=args.force,
            random_only=args.random_only,
        )
    except ExportError as exc:
        print(f"ht export: {exc}", file=sys.stderr)
        return 1
    manifest = json.loads((out / "manifest.json").read_text())
    check = manifest["export"]["check"]
    print(
        f"bundle {out}: variant {manifest['variant']}, H={manifest['horizon']}, "
        f"ORT vs torch max abs {check['max_abs_actions_norm']:.2e} (tol {check['tol']:g})"
    )
    if not args.quantize:
        return 0
    from ht_service.export import run_split

    train, val = run_split(args.run)
    calibration = _episode_paths(args.calibration_episodes or []) or train
    held_out = _episode_paths(args.eval_episodes or []) or val
    q_out = (
        Path(args.quantized_out)
        if args.quantized_out
        else out.with_name(f"{out.name}-{args.quantize}")
    )
    return _quantize(args, out, q_out, calibration, held_out)


def _parse_schemes(text: str | None) -> dict[str, str] | None:
    if not text:
        return None
    out: dict[str, str] = {}
    for part in text.split(","):
        role, sep, scheme = part.partition("=")
        if not sep:
            raise ValueError(
                f"--schemes takes graph=scheme pairs (vision=static,...), got {part!r}"
            )
        out[role.strip()] = scheme.strip()
    return out


def _quantize(
    args: argparse.Namespace, src: Path, out: Path, calibration: list[Path], held_out: list[Path]
) -> int:
    from ht_service.quantize import ACCURACY_NAME, QuantizeError, quantize_bundle, summarize_report

    try:
        path = quantize_bundle(
            src,
            out,
            mode=args.quantize,
            calibration_episodes=calibration,
            eval_episodes=held_out,
            schemes=_parse_schemes(args.schemes),
            n_calibration=args.n_calibration,
            n_eval=args.n_eval,
            overwrite=args.force,
        )
    except (QuantizeError, ValueError) as exc:
        print(f"ht: quantize: {exc}", file=sys.stderr)
        return 1
    report = json.loads((path / ACCURACY_NAME).read_text())
    graphs = report["precision"]["graphs"]
    print(f"{args.quantize} bundle {path}: graphs {graphs}; report {path / ACCURACY_NAME}")
    print(summarize_report(report))
    return 0


def _cmd_quantize(args: argparse.Namespace) -> int:
    return _quantize(
        args,
        Path(args.bundle),
        Path(args.out),
        _episode_paths(args.calibration_episodes or []),
        _episode_paths(args.eval_episodes or []),
    )


def _add_quantize_options(p: argparse.ArgumentParser, in_export: bool) -> None:
    p.add_argument(
        "--calibration-episodes",
        nargs="*",
        metavar="EP",
        help="episode files or folders to calibrate int8 activation ranges on"
        + (" (default: the run's training split)" if in_export else ""),
    )
    p.add_argument(
        "--eval-episodes",
        nargs="*",
        metavar="EP",
        help="held-out episodes for the accuracy report against the float bundle (default: "
        + (
            "the run's validation split)"
            if in_export
            else "the last quarter of the calibration episodes, then not used for calibration)"
        ),
    )
    p.add_argument(
        "--schemes",
        help="int8 scheme per graph, e.g. vision=static,audio=static,fusion=static (the "
        "default); a scheme is static, dynamic or float",
    )
    p.add_argument("--n-calibration", type=int, default=64, help="calibration observations")
    p.add_argument("--n-eval", type=int, default=64, help="observations in the accuracy report")


def _cmd_verify(args: argparse.Namespace) -> int:
    from ht_service.bundle import verify_bundle

    report = verify_bundle(args.bundle, check_graphs=not args.no_graphs)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    elif report.ok:
        print(
            f"ok: {report.bundle_dir} (id {report.bundle_id}); files {report.checked_files}; "
            f"graphs {report.checked_graphs}"
        )
    else:
        for p in report.problems:
            print(f"problem: {p}", file=sys.stderr)
    return 0 if report.ok else 1


def build_default_bundle(
    out: str | Path,
    *,
    episodes: int = DEFAULT_EPISODES,
    epochs: int = DEFAULT_EPOCHS,
    seed: int = DEFAULT_SEED,
    work_dir: str | Path | None = None,
) -> Path:
    """Synthetic episodes -> tiny model trained briefly -> exported, checked bundle at ``out``."""
    import torch

    from ht_service.export import export_bundle
    from ht_service.policy import ModelConfig, TrainConfig, load_run
    from ht_service.policy.train import train
    from ht_service.synthetic import write_synthetic_dataset

    torch.manual_seed(seed)
    with tempfile.TemporaryDirectory(prefix="ht-default-", dir=work_dir) as tmp:
        data = Path(tmp) / "episodes"
        run = Path(tmp) / "run"
        paths = write_synthetic_dataset(data, episodes, seed=seed)
        cfg = ModelConfig.tiny()
        tcfg = TrainConfig.tiny(epochs=epochs, patience=epochs, seed=seed, num_threads=2)
        train(data, run, cfg, tcfg, progress=False, device="cpu")
        net, cfg, norm = load_run(run)
        return export_bundle(
            net,
            cfg,
            norm,
            out,
            check_episodes=paths[:2],
            run_dir=run,
            training={
                "default_bundle": True,
                "data": f"ht_service.synthetic.write_synthetic_dataset(n={episodes}, seed={seed})",
                "recipe": f"ModelConfig.tiny(), TrainConfig.tiny(epochs={epochs}), cpu",
                "command": "ht bundle build-default",
            },
            overwrite=True,
        )


def _cmd_build_default(args: argparse.Namespace) -> int:
    from ht_service.bundle import DEFAULT_BUNDLE_DIR

    out = Path(args.out) if args.out else DEFAULT_BUNDLE_DIR
    path = build_default_bundle(out, episodes=args.episodes, epochs=args.epochs, seed=args.seed)
    size = sum(p.stat().st_size for p in path.iterdir())
    print(f"default bundle written to {path} ({size / 1e6:.2f} MB)")
    return 0


def _cmd_score(args: argparse.Namespace) -> int:
    import numpy as np

    from ht_service.bundle import DEFAULT_BUNDLE_DIR
    from ht_service.runtime import BundlePolicy
    from ht_service.scoring import score_episodes

    bundle = Path(args.bundle) if args.bundle else DEFAULT_BUNDLE_DIR
    paths = _episode_paths(args.episodes)
    if not paths:
        print("ht score: no episode files given", file=sys.stderr)
        return 2
    if not args.ray and (args.ray_address or args.actors):
        print("ht score: --ray-address and --actors need --ray", file=sys.stderr)
        return 2

    def progress(done: int, steps: int) -> None:
        if not args.quiet:
            print(f"\r{done}/{len(paths)} episodes, {steps} steps", end="", file=sys.stderr)

    if args.ray:
        from ht_service.bundle import load_manifest
        from ht_service.scoring_ray import score_episodes_ray

        try:
            result = score_episodes_ray(
                bundle,
                paths,
                stride=args.stride,
                batch=args.batch,
                actors=args.actors,
                threads=args.threads or 1,
                address=args.ray_address,
                progress=progress,
            )
        except (ValueError, ImportError, ConnectionError) as exc:  # no cluster at the address
            print(f"ht score --ray: {exc}", file=sys.stderr)
            return 2
        # as BundlePolicy holds it (float32), so the table matches the local scorer's
        manifest = load_manifest(bundle)
        std_values = np.asarray(manifest["action_normalization"]["std"], dtype=np.float32)
    else:
        policy = BundlePolicy(bundle, threads=args.threads)
        result = score_episodes(
            policy, paths, stride=args.stride, batch=args.batch, progress=progress
        )
        std_values = policy.action_std
    if not args.quiet:
        print(file=sys.stderr)
    std = np.asarray(std_values, dtype=np.float64)
    data: dict[str, Any] = result.to_dict(std, include_steps=not args.no_steps)
    if args.json:
        text = json.dumps(data, indent=2)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text)
    if args.csv:
        Path(args.csv).write_text(result.steps_csv(std))
    if args.episodes_csv:
        Path(args.episodes_csv).write_text(result.episodes_csv())
    s = data["summary"]
    if args.json != "-":
        print(
            f"{s['episodes']} episodes ({s['episodes_failed']} failed), {s['steps']} steps; "
            f"normalised MSE {s['mse_norm']}, chunk MSE {s['mse_norm_chunk']}"
        )
        for e in data["episodes"]:
            if not e["ok"]:
                print(f"  {e['name']}: FAILED: {e['error']}")
    return 0 if s["episodes_failed"] == 0 else 1


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("export", help="export a trained run to an ONNX bundle")
    p.add_argument("run", help="run folder written by `ht train --out RUN`")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument(
        "--check-episodes",
        nargs="*",
        metavar="EP",
        help="episode files or folders for the ORT-vs-torch check on real inputs "
        "(default: the run's own validation episodes)",
    )
    p.add_argument(
        "--random-only",
        action="store_true",
        help="allow the check on random inputs alone when no episode is available",
    )
    p.add_argument("--tol", type=float, default=1e-4, help="max abs action difference allowed")
    p.add_argument("--force", action="store_true", help="replace an existing bundle folder")
    p.add_argument(
        "--quantize",
        choices=("int8", "fp16"),
        help="also write a reduced-precision copy (the float bundle stays as well, and stays "
        "the one to serve unless its accuracy report says otherwise; docs/bundle.md)",
    )
    p.add_argument("--quantized-out", help="folder for that copy (default: OUT-int8 / OUT-fp16)")
    _add_quantize_options(p, in_export=True)
    p.set_defaults(func=_cmd_export)

    b = subparsers.add_parser("bundle", help="bundle tools")
    bsub = b.add_subparsers(dest="bundle_command", required=True)
    v = bsub.add_parser("verify", help="re-check a bundle's hashes, schema and graph shapes")
    v.add_argument("bundle")
    v.add_argument("--json", action="store_true")
    v.add_argument("--no-graphs", action="store_true", help="skip loading the ONNX graphs")
    v.set_defaults(func=_cmd_verify)
    q = bsub.add_parser(
        "quantize",
        help="write an int8 or fp16 copy of a float bundle, with its accuracy report",
    )
    q.add_argument("bundle", help="the float32 bundle")
    q.add_argument("--out", required=True, help="bundle folder to write")
    q.add_argument("--mode", dest="quantize", choices=("int8", "fp16"), default="int8")
    q.add_argument("--force", action="store_true", help="replace an existing bundle folder")
    _add_quantize_options(q, in_export=False)
    q.set_defaults(func=_cmd_quantize)
    d = bsub.add_parser(
        "build-default",
        help="rebuild ht_service/data/default_bundle (synthetic data, tiny model, brief training)",
    )
    d.add_argument("--out", help="folder (default: the package's default bundle)")
    d.add_argument("--episodes", type=int, default=DEFAULT_EPISODES)
    d.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS)
    d.add_argument("--seed", type=int, default=DEFAULT_SEED)
    d.set_defaults(func=_cmd_build_default)

    s = subparsers.add_parser("score", help="score a bundle on episode files (offline)")
    s.add_argument("episodes", nargs="+", help="episode files or folders of them")
    s.add_argument("--bundle", help="bundle folder (default: the default bundle)")
    s.add_argument("--stride", type=int, default=1, help="score every k-th control step")
    s.add_argument("--batch", type=int, default=16)
    s.add_argument(
        "--threads", type=int, default=None, help="ONNX Runtime threads (per actor with --ray)"
    )
    s.add_argument(
        "--ray", action="store_true", help="score on Ray: Ray Data over the files, an actor pool"
    )
    s.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="with --ray: 'auto' (this machine's cluster) or ray://host:10001; "
        "default: a local Ray instance",
    )
    s.add_argument(
        "--actors", type=int, default=None, help="with --ray: actor pool size (CPUs // threads)"
    )
    s.add_argument("--json", metavar="PATH", help="write the result JSON ('-' for stdout)")
    s.add_argument("--csv", metavar="PATH", help="write the per-step CSV")
    s.add_argument("--episodes-csv", metavar="PATH", help="write the per-episode CSV")
    s.add_argument("--no-steps", action="store_true", help="leave per-step rows out of the JSON")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_score)
