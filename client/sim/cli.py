"""`ht sim demos`, `ht sim eval` and `ht sim bench`. Heavy imports (MuJoCo, the client) happen
inside the handlers, so `ht --help` stays fast and works without the simulator installed."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

TASK_NAMES = ("spatula", "spoon", "zipper")  # client.sim.tasks.TASKS


def _render_size(text: str) -> tuple[int, int] | None:
    """'480x640' (height x width) or 'none'."""
    if text.lower() in ("none", "off", "0"):
        return None
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"--render must be HEIGHTxWIDTH (e.g. 480x640) or 'none', got {text!r}"
        ) from exc
    if h <= 0 or w <= 0 or h > 2160 or w > 3840:
        raise argparse.ArgumentTypeError(f"--render out of range: {text!r}")
    return h, w


def _nonneg_int(text: str) -> int:
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return v


def _pos_int(text: str) -> int:
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def register(subparsers) -> None:
    sim = subparsers.add_parser("sim", help="MuJoCo simulator: demonstrations, closed-loop eval")
    sub = sim.add_subparsers(dest="sim_command", required=True)

    demos = sub.add_parser("demos", help="write scripted-expert demonstrations as episode files")
    demos.add_argument("--task", required=True, choices=TASK_NAMES)
    demos.add_argument("-n", type=_pos_int, required=True, help="number of episodes")
    demos.add_argument("--out", required=True, type=Path, help="output folder")
    demos.add_argument("--setting", default="train", choices=("train", "test"))
    demos.add_argument("--seed", type=_nonneg_int, default=0, help="first episode seed")
    demos.add_argument("--render", type=_render_size, default=(480, 640), help="HxW or none")
    demos.add_argument("--jpeg-quality", type=int, default=90)
    demos.add_argument(
        "--keep-failures", action="store_true", help="also keep episodes the expert failed"
    )
    demos.set_defaults(func=_cmd_demos)

    ev = sub.add_parser("eval", help="closed-loop evaluation of a served policy")
    ev.add_argument("--task", required=True, choices=TASK_NAMES)
    ev.add_argument("--server", required=True, help="http://host:port of the policy service")
    ev.add_argument("-n", type=_pos_int, default=20, help="episodes per setting")
    ev.add_argument("--settings", default="train,test", help="comma-separated: train,test")
    ev.add_argument("--seed", type=_nonneg_int, default=1000, help="first episode seed")
    ev.add_argument(
        "--h", type=_pos_int, default=None,
        help="actions executed per chunk (default: the served bundle's default_h)",
    )  # fmt: skip
    ev.add_argument("--token", default=None, help="bearer token (or HT_TOKEN)")
    ev.add_argument("--render", type=_render_size, default=(480, 640), help="HxW")
    ev.add_argument("--out", type=Path, default=None, help="write the JSON report here")
    ev.add_argument("--record", type=Path, default=None, help="record rollouts to this folder")
    ev.add_argument(
        "--rerun", type=Path, default=None, metavar="FOLDER",
        help="log each episode live to FOLDER/<task>_<setting>_<seed>.rrd (rerun)",
    )  # fmt: skip
    ev.add_argument(
        "--duration", type=float, default=None, help="seconds per episode (default: task limit)"
    )
    ev.set_defaults(func=_cmd_eval)

    play = sub.add_parser(
        "play", help="unlabelled exploratory episodes (random contact-making strokes)"
    )
    play.add_argument("--task", required=True, choices=TASK_NAMES)
    play.add_argument("-n", type=_pos_int, required=True, help="number of episodes")
    play.add_argument("--out", required=True, type=Path, help="output folder")
    play.add_argument("--setting", default="train", choices=("train", "test"))
    play.add_argument("--seed", type=_nonneg_int, default=0, help="first episode seed")
    play.add_argument("--render", type=_render_size, default=(240, 320), help="HxW")
    play.add_argument("--jpeg-quality", type=int, default=90)
    play.set_defaults(func=_cmd_play)

    bench = sub.add_parser("bench", help="ms per control step with and without rendering")
    bench.add_argument("--task", default="spatula", choices=TASK_NAMES)
    bench.add_argument("--render", type=_render_size, default=(480, 640))
    bench.add_argument("--episodes", type=_pos_int, default=2)
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(func=_cmd_bench)


def _cmd_demos(args) -> int:
    from client.sim.runner import run_expert_episode, summarize
    from client.sim.tasks import make_task

    args.out.mkdir(parents=True, exist_ok=True)
    task = make_task(args.task, render_size=args.render, jpeg_quality=args.jpeg_quality)
    results = []
    try:
        for k in range(args.n):
            seed = args.seed + k
            path = args.out / f"{args.task}_{args.setting}_{seed:05d}.h5"
            r = run_expert_episode(task, seed, args.setting, out_path=path)
            if not r.success and not args.keep_failures and r.path:
                Path(r.path).unlink(missing_ok=True)
                r.path = None
            results.append(r)
            print(json.dumps(r.to_dict()), flush=True)
    finally:
        task.close()
    summary = summarize(results)
    print(json.dumps({"task": args.task, "out": str(args.out), "summary": summary}), flush=True)
    return 0


def _cmd_play(args) -> int:
    from client.sim.play import run_play_episode
    from client.sim.tasks import make_task

    if args.render is None:
        print("--render none is not allowed for play: pre-training needs camera frames")
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    task = make_task(args.task, render_size=args.render, jpeg_quality=args.jpeg_quality)
    try:
        for k in range(args.n):
            seed = args.seed + k
            path = args.out / f"{args.task}_play_{args.setting}_{seed:05d}.h5"
            print(json.dumps(run_play_episode(task, seed, args.setting, out_path=path)), flush=True)
    finally:
        task.close()
    return 0


def _cmd_eval(args) -> int:
    import os

    from client.sim.evaluate import evaluate
    from client.sim.tasks import SETTINGS, make_task

    settings = tuple(s.strip() for s in args.settings.split(",") if s.strip())
    bad = [s for s in settings if s not in SETTINGS]
    if bad or not settings:
        print(f"--settings must be a comma-separated subset of {SETTINGS}, got {args.settings!r}")
        return 2
    if args.duration is not None and not args.duration > 0:
        print(f"--duration must be positive, got {args.duration}")
        return 2
    if args.render is None:
        print("--render none is not allowed for eval: the policy needs camera frames")
        return 2
    token = args.token or os.environ.get("HT_TOKEN")
    task = make_task(args.task, render_size=args.render)
    try:
        report = evaluate(
            task,
            args.server,
            args.n,
            settings,
            seed=args.seed,
            token=token,
            h=args.h,
            out_dir=args.record,
            duration_s=args.duration,
            log=lambda line: print(line, file=sys.stderr, flush=True),
            rerun_dir=args.rerun,
        )
    finally:
        task.close()
    text = json.dumps(report, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(json.dumps({"task": report["task"], "per_setting": report["per_setting"]}, indent=2))
    return 0


def bench(task_name: str, render_size, episodes: int = 2) -> dict:
    """Mean wall ms per 30 Hz control step (expert + safety layer + physics + audio + camera)
    for the given render size, and the same without a camera."""
    from client.sim.runner import run_expert_episode
    from client.sim.tasks import make_task

    out = {"task": task_name}
    for label, size in (("no_render", None), ("render", render_size)):
        task = make_task(task_name, render_size=size)
        steps = 0
        t0 = time.perf_counter()
        for seed in range(episodes):
            steps += run_expert_episode(task, seed).steps
        wall = time.perf_counter() - t0
        task.close()
        key = label if size is None else f"render_{size[0]}x{size[1]}"
        out[f"ms_per_step_{key}"] = round(1000 * wall / steps, 2)
    return out


def _cmd_bench(args) -> int:
    result = bench(args.task, args.render or (480, 640), args.episodes)
    print(json.dumps(result) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0
