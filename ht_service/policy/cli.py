"""`ht train`, `ht train-byola`, `ht pretrain avid` and `ht policy params|convert-weights|tsne`.

Handlers import torch lazily so that `ht --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from ht_service.policy.config import DEFAULT_VARIANT, VARIANTS


def register(subparsers: argparse._SubParsersAction) -> None:
    t = subparsers.add_parser(
        "train", help="behaviour-cloning training on a folder of episodes (paper recipe)"
    )
    t.add_argument("--episodes", required=True, help="folder of episode .h5 files")
    t.add_argument("--out", required=True, help="run folder to write (model.pt, metrics, plots)")
    t.add_argument("--config", choices=["paper", "tiny"], default="paper")
    t.add_argument(
        "--variant",
        choices=VARIANTS,
        default=DEFAULT_VARIANT,
        help=f"default {DEFAULT_VARIANT} (random audio encoder); avid and frozen_audio need "
        "AVID audio weights in --encoders",
    )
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
    t.add_argument(
        "--encoders",
        nargs="+",
        metavar="FILE",
        help="encoder weights: ht policy convert-weights output (R3M vision, AudioSet AVID "
        "audio) and/or RUN/encoders.safetensors of ht pretrain avid (in-domain AVID audio)",
    )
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

    pre = subparsers.add_parser("pretrain", help="self-supervised encoder pre-training")
    psub = pre.add_subparsers(dest="pretrain_command", required=True)
    a = psub.add_parser(
        "avid",
        help="AVID audio-visual instance discrimination (+ CMA) on a folder of episodes; writes "
        "RUN/encoders.safetensors for ht train --encoders",
    )
    a.add_argument("--episodes", required=True, help="folder of episode .h5 files (any: play)")
    a.add_argument("--out", required=True, help="run folder")
    a.add_argument("--config", choices=["paper", "tiny"], default="paper")
    a.add_argument("--epochs", type=int)
    a.add_argument("--batch-size", type=int)
    a.add_argument("--lr", type=float)
    a.add_argument("--seed", type=int)
    a.add_argument("--audio-width", type=int, help="AVID Conv2D stem width (64: the real one)")
    a.add_argument("--video-width", type=int)
    a.add_argument("--negatives", type=int, help="negatives per clip (AVID: 1024)")
    a.add_argument("--temperature", type=float)
    a.add_argument("--momentum", type=float, help="memory-bank momentum (AVID: 0.5)")
    a.add_argument("--memory-size", type=int, help="at most this many training clips (slots)")
    a.add_argument("--loss", choices=["nce", "infonce"])
    a.add_argument(
        "--in-batch-weight",
        type=float,
        help="weight of an extra in-batch cross-modal InfoNCE term (default 0: AVID's alone)",
    )
    a.add_argument(
        "--same-episode-negatives",
        type=float,
        help="share of negatives from the clip's own episode (default 0: AVID's uniform)",
    )
    a.add_argument("--cma", action="store_true", help="add the cross-modal agreement stage")
    a.add_argument("--cma-start-epoch", type=int)
    a.add_argument("--clip-stride", type=int, help="one clip every N control steps")
    a.add_argument("--crop", type=int, help="image crop (resize is crop * 8 / 7)")
    a.add_argument("--retrieval-n", type=int, help="held-out clips for the retrieval check")
    a.add_argument("--val-fraction", type=float)
    a.add_argument("--frontend", help="audio frontend preset (default paper16k; avid24k when "
                   "--init-audio holds AudioSet weights)")  # fmt: skip
    a.add_argument(
        "--init-audio",
        help="start the audio network from AVID weights (converted encoders file or the AVID-CMA "
        "checkpoint): fine-tuning",
    )
    a.add_argument("--resume", action="store_true", help="continue from RUN/last.pt")
    a.add_argument("--device")
    a.add_argument("--threads", type=int)
    a.add_argument("--no-progress", action="store_true")
    a.add_argument("--stop-after", type=int, help=argparse.SUPPRESS)
    a.set_defaults(func=_pretrain_avid)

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
    from ht_service.policy.train import check_pretrained_audio, train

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
    try:
        check_pretrained_audio(cfg, args.encoders, bool(args.frontend))
    except ValueError as exc:  # the usage error, before any data is read
        print(f"ht train: {exc}", file=sys.stderr)
        return 2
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
        frontend_chosen=bool(args.frontend),
    )
    print(json.dumps(record, indent=2))
    return 0


def _pretrain_avid(args: argparse.Namespace) -> int:
    _logging()
    from ht_service.policy.avid import pretrain_avid
    from ht_service.policy.config import AvidConfig

    overrides: dict = {}
    names = {"epochs": "epochs", "batch_size": "batch_size", "lr": "lr", "seed": "seed",
             "audio_width": "audio_width", "video_width": "video_width",
             "negatives": "num_negatives", "temperature": "temperature", "momentum": "momentum",
             "memory_size": "memory_size", "loss": "loss", "cma_start_epoch": "cma_start_epoch",
             "clip_stride": "clip_stride", "retrieval_n": "retrieval_n",
             "val_fraction": "val_fraction", "frontend": "frontend_preset",
             "same_episode_negatives": "same_episode_negatives",
             "in_batch_weight": "in_batch_weight"}  # fmt: skip
    for arg, field in names.items():
        v = getattr(args, arg)
        if v is not None:
            overrides[field] = v
    if args.cma:
        overrides["cma"] = True
    if args.crop:
        overrides["crop"] = args.crop
        overrides["resize_short"] = round(args.crop * 8 / 7)
    if args.threads:
        overrides["num_threads"] = args.threads
    if args.init_audio and not args.frontend:
        from ht_service.policy.avid import init_audio_frontend

        trained_on = init_audio_frontend(args.init_audio)
        if trained_on:
            overrides["frontend_preset"] = trained_on
            print(
                f"ht pretrain avid: --init-audio weights were trained on the {trained_on!r} "
                "frontend; using it (pass --frontend to choose another)",
                file=sys.stderr,
            )
    if args.init_audio and "audio_width" not in overrides:
        overrides["audio_width"] = 64  # the published network
    try:
        cfg = AvidConfig.named(args.config, **overrides)
        record = pretrain_avid(
            args.episodes, args.out, cfg, init_audio=args.init_audio, resume=args.resume,
            progress=not args.no_progress, device=args.device, stop_after_epochs=args.stop_after,
        )  # fmt: skip
    except (ValueError, FileNotFoundError) as exc:
        print(f"ht pretrain avid: {exc}", file=sys.stderr)
        return 2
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
