"""`ht train`, `ht train-byola` and `ht policy params|convert-weights|tsne`.

Handlers import torch lazily so that `ht --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from ht_service.policy.config import VARIANTS


def register(subparsers: argparse._SubParsersAction) -> None:
    t = subparsers.add_parser(
        "train", help="behaviour-cloning training on a folder of episodes (paper recipe)"
    )
    t.add_argument("--episodes", required=True, help="folder of episode .h5 files")
    t.add_argument("--out", required=True, help="run folder to write (model.pt, metrics, plots)")
    t.add_argument("--config", choices=["paper", "tiny"], default="paper")
    t.add_argument("--variant", choices=VARIANTS, default="avid")
    t.add_argument("--epochs", type=int, help="maximum epochs (default: config's, paper 100)")
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--patience", type=int)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--horizon", type=int, help="H predicted actions (default 8)")
    t.add_argument(
        "--control-rate",
        type=float,
        help="the episodes' control rate in Hz (default 30; every episode must have it)",
    )
    t.add_argument("--frontend", help="audio frontend preset (default: the config's, paper16k)")
    t.add_argument("--val-fraction", type=float, help="share of episodes held out (default 0.2)")
    t.add_argument(
        "--max-train-episodes", type=int, help="use a seeded subset of the training episodes"
    )
    t.add_argument(
        "--step-stride",
        type=int,
        help="samples are every N-th control step of each episode, for training and validation "
        "(default 1: every step, the paper recipe; targets keep every step's actions)",
    )
    t.add_argument("--encoders", help="converted R3M/AVID weights (ht policy convert-weights)")
    t.add_argument("--byola", help="BYOL-A encoder weights (ht train-byola output) for byola")
    t.add_argument("--resume", action="store_true", help="continue from RUN/last.pt")
    t.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    t.add_argument("--threads", type=int, help="torch CPU threads")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--stop-after", type=int, help=argparse.SUPPRESS)  # simulate interruption
    t.set_defaults(func=_train)

    b = subparsers.add_parser("train-byola", help="BYOL-A in-domain audio encoder pre-training")
    b.add_argument("--episodes", required=True)
    b.add_argument("--out", required=True)
    b.add_argument("--config", choices=["paper", "tiny"], default="paper")
    b.add_argument("--epochs", type=int)
    b.add_argument("--batch-size", type=int)
    b.add_argument("--lr", type=float)
    b.add_argument("--seed", type=int)
    b.add_argument("--device")
    b.add_argument("--threads", type=int)
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(func=_train_byola)

    p = subparsers.add_parser("policy", help="inspect models, convert pretrained weights, t-SNE")
    sub = p.add_subparsers(dest="policy_command", required=True)
    pp = sub.add_parser("params", help="print parameter counts")
    pp.add_argument("--config", choices=["paper", "tiny"], default="paper")
    pp.add_argument("--variant", choices=[*VARIANTS, "all"], default="avid")
    pp.add_argument("--json", action="store_true")
    pp.set_defaults(func=_params)

    cw = sub.add_parser(
        "convert-weights", help="extract AVID/R3M/BYOL-A encoder weights into one safetensors file"
    )
    cw.add_argument("--avid", help="AVID-CMA checkpoint.pth.tar")
    cw.add_argument("--r3m", help="R3M resnet18 model.pt")
    cw.add_argument("--byola", help="BYOL-A AudioNTT2020 .pth state dict")
    cw.add_argument("--out", required=True, help="output .safetensors file")
    cw.set_defaults(func=_convert)

    ts = sub.add_parser("tsne", help="t-SNE figure of fused embeddings along trajectories")
    ts.add_argument("--run", required=True)
    ts.add_argument("--episodes", required=True)
    ts.add_argument("--out", required=True, help="PNG file")
    ts.add_argument("--perplexity", type=float, default=30.0)
    ts.add_argument("--seed", type=int, default=0)
    ts.add_argument("--stride", type=int, default=1, help="use every N-th step")
    ts.set_defaults(func=_tsne)


def _logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _train(args: argparse.Namespace) -> int:
    _logging()
    from ht_service.policy.config import ModelConfig, TrainConfig
    from ht_service.policy.train import train

    overrides = {}
    for key in ("epochs", "batch_size", "lr", "patience", "val_fraction", "max_train_episodes",
                "step_stride"):  # fmt: skip
        v = getattr(args, key)
        if v is not None:
            overrides[key] = v
    overrides["seed"] = args.seed
    if args.threads:
        overrides["num_threads"] = args.threads
    mcfg_over: dict = {"horizon": args.horizon} if args.horizon else {}
    if args.control_rate:
        mcfg_over["control_rate_hz"] = float(args.control_rate)
    if args.frontend:
        key = "byola_frontend_preset" if args.variant == "byola" else "frontend_preset"
        mcfg_over[key] = args.frontend
    cfg = ModelConfig.named(args.config, args.variant, **mcfg_over)
    tcfg = TrainConfig.named(args.config, **overrides)
    record = train(
        args.episodes,
        args.out,
        cfg,
        tcfg,
        encoders=args.encoders,
        byola=args.byola,
        resume=args.resume,
        stop_after_epochs=args.stop_after,
        progress=not args.no_progress,
        device=args.device,
    )
    print(json.dumps(record, indent=2))
    return 0


def _train_byola(args: argparse.Namespace) -> int:
    _logging()
    from ht_service.policy.byola import pretrain_byola
    from ht_service.policy.config import ByolConfig

    overrides = {}
    for key in ("epochs", "batch_size", "lr", "seed"):
        v = getattr(args, key)
        if v is not None:
            overrides[key] = v
    if args.threads:
        overrides["num_threads"] = args.threads
    cfg = ByolConfig.named(args.config, **overrides)
    record = pretrain_byola(
        args.episodes, args.out, cfg, progress=not args.no_progress, device=args.device
    )
    print(json.dumps(record, indent=2))
    return 0


def _params(args: argparse.Namespace) -> int:
    from ht_service.policy.config import ModelConfig
    from ht_service.policy.model import PolicyNet, count_parameters

    variants = VARIANTS if args.variant == "all" else (args.variant,)
    rows = {}
    for v in variants:
        rows[v] = count_parameters(PolicyNet(ModelConfig.named(args.config, v)))
    if args.json:
        print(json.dumps({"config": args.config, "parameters": rows}, indent=2))
        return 0
    print(f"config {args.config}")
    for v, c in rows.items():
        print(
            f"  {v:>12}: total {c['total'] / 1e6:7.3f} M  (vision {c['vision_encoder']:,}, "
            f"audio {c['audio_encoder']:,}, fusion {c['fusion_head']:,}; "
            f"trainable {c['trainable']:,})"
        )
    return 0


def _convert(args: argparse.Namespace) -> int:
    from ht_service.policy.checkpoints import CheckpointError, convert_weights

    if not (args.avid or args.r3m or args.byola):
        print("convert-weights: give at least one of --avid, --r3m, --byola", file=sys.stderr)
        return 2
    try:
        info = convert_weights(args.out, avid=args.avid, r3m=args.r3m, byola=args.byola)
    except (CheckpointError, FileNotFoundError) as exc:
        print(f"convert-weights: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(info, indent=2))
    return 0


def _tsne(args: argparse.Namespace) -> int:
    from ht_service.policy.tsne import tsne_figure

    info = tsne_figure(
        args.run,
        args.episodes,
        args.out,
        perplexity=args.perplexity,
        seed=args.seed,
        step_stride=args.stride,
    )
    info.pop("embedding", None)
    print(json.dumps(info, indent=2))
    return 0
