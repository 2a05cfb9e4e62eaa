"""`ht evidence run|report|estimate`: the paper's comparison in simulation, from one command.

Heavy imports happen inside the handlers, so `ht --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from ht_service.evidence.presets import PRESETS

__all__ = ["register"]

DEFAULT_PUBLISH = "docs/results.md"


def register(subparsers: argparse._SubParsersAction) -> None:
    ev = subparsers.add_parser(
        "evidence", help="reproduce the paper's comparison in simulation through the service"
    )
    sub = ev.add_subparsers(dest="evidence_command", required=True)

    r = sub.add_parser("run", help="demos -> training -> export -> serving -> rollouts -> report")
    r.add_argument("--preset", choices=tuple(PRESETS), default="compact")
    r.add_argument("--out", required=True, help="run folder (resumable: finished items are kept)")
    r.add_argument(
        "--encoders",
        help="converted AVID/R3M weights (ht policy convert-weights); adds the avid and "
        "frozen_audio variants (paper preset only)",
    )
    r.add_argument("--tasks", help="comma-separated subset of the preset's tasks")
    r.add_argument(
        "--stages",
        help="comma-separated subset of demos,byola,train,export,eval,brackets,tsne (default: all)",
    )
    r.add_argument(
        "--publish",
        default=DEFAULT_PUBLISH,
        help=f"also write the report here, with its files in a folder beside it (default "
        f"{DEFAULT_PUBLISH}, when that folder exists; 'none' to skip)",
    )
    r.add_argument(
        "--replan", action="store_true", help="accept an OUT folder made with another plan"
    )
    r.add_argument(
        "--variants",
        help="comma-separated subset of the plan's variants to train, export and evaluate "
        "(the plan keeps them all)",
    )
    r.add_argument(
        "--shard",
        default="0/1",
        help="i/n: do every n-th item of each stage from the i-th, so n processes share one OUT "
        "folder (run the stages in order: demos, then byola,avid, then the rest; the report "
        "waits for all: run `ht evidence report` after the last)",
    )
    r.set_defaults(func=_cmd_run)

    rep = sub.add_parser("report", help="(re)write the report of a run folder")
    rep.add_argument("out", help="run folder of `ht evidence run`")
    rep.add_argument("--publish", default="none", help="also write the report here")
    rep.set_defaults(func=_cmd_report)

    est = sub.add_parser("estimate", help="extrapolate a preset's time from a finished run")
    est.add_argument("out", help="run folder whose timings to use (e.g. the smoke run)")
    est.add_argument("--preset", choices=tuple(PRESETS), default="compact")
    est.add_argument("--avid", action="store_true", help="count the AVID variants too")
    est.add_argument(
        "--step-stride",
        type=int,
        help="assume this training step stride (default: the "
        "preset's, where `ht train` supports it)",
    )
    est.add_argument(
        "--basis",
        choices=("wall", "cpu"),
        default="wall",
        help="wall: seconds as measured (at that machine's load); cpu: CPU seconds (an idle "
        "machine, one core busy at a time)",
    )
    est.add_argument("--json", action="store_true")
    est.set_defaults(func=_cmd_estimate)

    pr = sub.add_parser(
        "precision",
        help="closed-loop success of a float32 bundle and its int8/fp16 copy, same seeds",
    )
    pr.add_argument("--bundle", required=True, help="the float32 bundle")
    pr.add_argument("--quantized", required=True, help="its copy from `ht bundle quantize`")
    pr.add_argument("--out", required=True, help="folder for precision.jsonl / precision.json")
    pr.add_argument("--task", default="spatula", help="a simulator task (as `ht sim eval`)")
    pr.add_argument("--setting", choices=("train", "test"), default="train")
    pr.add_argument("--rollouts", type=int, default=10, help="rollouts per bundle")
    pr.add_argument("--first-seed", type=int, default=10_000)
    pr.add_argument("--h", type=int, default=2, help="actions executed per chunk")
    pr.add_argument("--duration", type=float, help="seconds per rollout (default: the task's)")
    pr.add_argument("--render", default="96x128", help="camera HxW (match the demonstrations)")
    pr.set_defaults(func=_cmd_precision)


def _publish(out: Path, target: str) -> Path | None:
    from ht_service.evidence.report import write_report

    if target.lower() == "none":
        return None
    md = Path(target)
    if not md.parent.is_dir():
        print(f"[evidence] not publishing: {md.parent} does not exist", file=sys.stderr)
        return None
    assets = md.parent / md.stem
    if assets.is_dir():
        if not ((assets / "summary.json").exists() or not any(assets.iterdir())):
            print(f"[evidence] not publishing: {assets} is not a report folder", file=sys.stderr)
            return None
        shutil.rmtree(assets)  # a previous report's files: replace them all
    return write_report(out, report_md=md)


def _cmd_run(args: argparse.Namespace) -> int:
    from ht_service.evidence.pipeline import Pipeline
    from ht_service.evidence.presets import get_preset
    from ht_service.evidence.report import write_report

    preset = get_preset(args.preset)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else None
    stages = [s.strip() for s in args.stages.split(",") if s.strip()] if args.stages else None
    try:
        i, _, n = args.shard.partition("/")
        if not (i.isdigit() and n.isdigit()):
            raise ValueError(f"--shard must be i/n (e.g. 0/2), got {args.shard!r}")
        only = [v.strip() for v in args.variants.split(",") if v.strip()] if args.variants else None
        pipe = Pipeline(
            preset, args.out, encoders=args.encoders, tasks=tasks, shard=(int(i), int(n)),
            only_variants=only,
        )  # fmt: skip
    except (ValueError, FileNotFoundError) as exc:
        print(f"ht evidence run: {exc}", file=sys.stderr)
        return 2
    plan = pipe.plan()
    print(
        f"[evidence] preset {preset.name}: tasks {', '.join(pipe.tasks)}; variants "
        f"{', '.join(pipe.variants)}; {plan['n_models']} models, {plan['n_rollouts']} rollouts",
        file=sys.stderr,
    )
    t0 = time.monotonic()
    try:
        pipe.run(stages=stages, replan=args.replan)
    except ValueError as exc:
        print(f"ht evidence run: {exc}", file=sys.stderr)
        return 2
    if pipe.shard[1] > 1:  # the other shards may still be running: no report yet
        print(json.dumps({"out": str(pipe.out), "shard": args.shard, "report": None}))
        return 0
    md = write_report(pipe.out)
    published = _publish(pipe.out, args.publish)
    print(
        json.dumps(
            {
                "out": str(pipe.out),
                "report": str(md),
                "published": str(published) if published else None,
                "wall_s": round(time.monotonic() - t0, 1),
            }
        )
    )
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from ht_service.evidence.report import write_report

    try:
        md = write_report(args.out)
    except FileNotFoundError as exc:
        print(f"ht evidence report: {exc}", file=sys.stderr)
        return 2
    published = _publish(Path(args.out), args.publish)
    print(json.dumps({"report": str(md), "published": str(published) if published else None}))
    return 0


def _cmd_estimate(args: argparse.Namespace) -> int:
    from ht_service.evidence.estimate import estimate
    from ht_service.evidence.presets import get_preset

    est = estimate(
        args.out,
        get_preset(args.preset),
        avid=args.avid,
        step_stride=args.step_stride,
        basis=args.basis,
    )
    if args.json:
        print(json.dumps(est, indent=2))
        return 0
    print(f"preset {est['target']} from the {args.basis} timings in {est['measured_in']}:")
    for k, v in est["stages_s"].items():
        print(f"  {k:>8}: {v / 60:6.1f} min")
    print(f"  {'total':>8}: {est['total_min']:6.1f} min  ({json.dumps(est['counts'])})")
    return 0


def _cmd_precision(args: argparse.Namespace) -> int:
    from ht_service.evidence.precision import compare_precision

    try:
        hh, ww = (int(v) for v in args.render.lower().split("x"))
        summary = compare_precision(
            args.bundle, args.quantized, args.out, task=args.task, rollouts=args.rollouts,
            first_seed=args.first_seed, setting=args.setting, h=args.h,
            duration_s=args.duration, render=(hh, ww),
            log=lambda m: print(m, file=sys.stderr),
        )  # fmt: skip
    except ValueError as exc:
        print(f"ht evidence precision: {exc}", file=sys.stderr)
        return 2
    for label, r in summary["rates"].items():
        lo, hi = r["ci95"]
        print(
            f"{label:>8}: {r['successes']}/{r['rollouts']} successes "
            f"({r['success_rate']:.0%}, 95% CI {lo:.0%}-{hi:.0%}), "
            f"mean reward {r['mean_reward']:.3f}"
        )
    print(f"paired over the same seeds: {json.dumps(summary['paired'])}")
    return 0
