"""How long a preset would take, extrapolated from the stage times measured in a finished run
(usually the smoke preset on the same machine).

Unit costs come from OUT/timings.jsonl: demonstrations (a fixed start-up cost plus seconds per
episode, by least squares over the demos items), training (per-epoch seconds per training
sample from the runs' own metrics, the median over runs, plus a start-up/data-loading cost
fitted against the number of samples), BYOL-A (seconds per window-epoch, start-up included: an
overestimate), export, server start-up, rollouts (wall seconds per
simulated second) and t-SNE. The target preset's counts (episodes, samples, epochs, rollouts) are
then multiplied out. Rollouts are counted at the task's full time limit (an upper bound: a
successful rollout ends early) and training at the preset's maximum epochs (early stopping can
only shorten it).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from client.sim.tasks import TASKS
from ht_service.evidence.pipeline import Pipeline, read_jsonl
from ht_service.evidence.presets import Preset

__all__ = ["TASK_LIMIT_S", "estimate", "unit_costs"]

# Each task's own time limit (client.sim.tasks imports no MuJoCo at module level).
TASK_LIMIT_S = {name: float(cls.max_duration_s) for name, cls in TASKS.items()}
TINY_DEFAULT_EPOCHS, PAPER_DEFAULT_EPOCHS = 10, 100
VAL_FRACTION = 0.2


def _fit(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """y = a + b x by least squares (b >= 0, a >= 0); a ratio when x does not vary."""
    x, y = np.asarray(xs, float), np.asarray(ys, float)
    if len(x) == 0:
        return 0.0, 0.0
    if len(set(xs)) < 2:
        return 0.0, float(y.sum() / max(x.sum(), 1e-9))
    b, a = np.polyfit(x, y, 1)
    if b < 0:
        return float(y.mean()), 0.0
    if a < 0:
        return 0.0, float(y.sum() / max(x.sum(), 1e-9))
    return float(a), float(b)


def unit_costs(out: str | Path, basis: str = "wall") -> dict[str, Any]:
    """Per-unit times measured in a run folder: `basis` "wall" (seconds on that machine at
    that load) or "cpu" (CPU seconds of the processes: what an otherwise idle machine would
    need with one core busy at a time, the pipeline's usual case)."""
    if basis not in ("wall", "cpu"):
        raise ValueError(f"basis must be 'wall' or 'cpu', got {basis!r}")
    t = read_jsonl(Path(out) / "timings.jsonl")
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in t:
        if row.get("ok", True) and (basis == "wall" or row.get("cpu_s") is not None):
            by[row["stage"]].append(row)
    col = "wall_s" if basis == "wall" else "cpu_s"
    if not by:
        raise ValueError(f"{out}: no {basis} timings recorded (timings.jsonl)")

    def scale(r: dict[str, Any]) -> float:  # epoch wall seconds -> this basis
        return 1.0 if basis == "wall" else float(r["cpu_s"]) / max(float(r["wall_s"]), 1e-9)

    demos = [r for r in by["demos"] if r.get("episodes")]
    d_a, d_b = _fit([r["episodes"] for r in demos], [r[col] for r in demos])
    steps = [(r["steps"], r["episodes"]) for r in demos if r.get("steps")]
    trains = [r for r in by["train"] if r.get("n_train_samples") and r.get("epoch_s")]
    # the median over runs of each run's per-sample epoch time: on a shared machine single
    # runs are slowed several-fold by other jobs' bursts, and the median is robust to that
    rates = [
        sum(r["epoch_s"]) * scale(r) / (r["n_train_samples"] * len(r["epoch_s"])) for r in trains
    ]
    per_sample_epoch = float(np.median(rates)) if rates else 0.0
    # start-up and data loading scale with the demonstration steps a run loads, which is
    # n_train_samples times the stride it trained with (plan.json): the estimate applies this
    # cost to the target's steps, whatever its stride
    plan_path = Path(out) / "plan.json"
    plan = json.loads(plan_path.read_text()) if plan_path.is_file() else {}
    run_stride = max(1, int(plan.get("train_step_stride_applied") or 1))
    o_a, o_b = _fit(
        [r["n_train_samples"] * run_stride for r in trains],
        [max(0.0, r[col] - sum(r["epoch_s"]) * scale(r)) for r in trains],
    )
    by_rows = [r for r in by["byola"] if r.get("windows") and r.get("epochs")]
    # a ratio, start-up included: two noisy points are too few for a line
    work = sum(r["windows"] * r["epochs"] for r in by_rows)
    b_a, b_b = 0.0, (sum(r[col] for r in by_rows) / work if work else 0.0)
    av_rows = [r for r in by["avid"] if r.get("clips") and r.get("epochs")]
    av_work = sum(r["clips"] * r["epochs"] for r in av_rows)
    av_b = sum(r[col] for r in av_rows) / av_work if av_work else 0.0

    def mean(stage: str) -> float:
        rows = by[stage]
        return float(np.mean([r[col] for r in rows])) if rows else 0.0

    rollouts = read_jsonl(Path(out) / "rollouts.jsonl")
    sim = sum(float(r.get("sim_time_s") or 0) for r in rollouts)
    if basis == "wall":
        wall = sum(float(r.get("wall_s") or 0) for r in rollouts)
        serve_start = mean("serve_start")
    else:  # client and server CPU per bundle, server start-up included
        wall = sum(float(r["cpu_s"]) for r in by["eval_bundle"])
        serve_start = 0.0
    loads = [r["load1"] for r in t if "load1" in r]
    return {
        "demo_startup_s": d_a,
        "demo_s_per_episode": d_b,
        "steps_per_episode": (sum(s for s, _ in steps) / sum(n for _, n in steps))
        if steps
        else 300.0,
        "train_epoch_s_per_sample": per_sample_epoch,
        "train_overhead_s": o_a,
        "train_overhead_s_per_sample": o_b,  # per demonstration step loaded
        "train_stride_measured": run_stride,
        "byola_startup_s": b_a,
        "byola_s_per_window_epoch": b_b,
        "avid_s_per_clip_epoch": av_b,
        "bracket_s": mean("brackets"),
        "export_s": mean("export"),
        "serve_start_s": serve_start,
        "tsne_s": mean("tsne"),
        "rollout_s_per_sim_s": wall / sim if sim else 0.0,
        "basis": basis,
        "mean_load1": float(np.mean(loads)) if loads else None,
        "n_timings": len(t),
    }


def estimate(
    out: str | Path,
    target: Preset,
    *,
    avid: bool = False,
    step_stride: int | None = None,
    basis: str = "wall",
) -> dict[str, Any]:
    """Seconds per stage for `target`, from the unit costs measured in run folder `out`.

    `step_stride`: training samples every n-th control step; None = the preset's stride where
    the installed trainer supports it, else 1 (every step)."""
    u = unit_costs(out, basis)
    if step_stride is None:
        from ht_service.evidence.pipeline import trainer_supports

        step_stride = target.train_step_stride if trainer_supports("--step-stride") else 1
    pipe = Pipeline.__new__(Pipeline)  # the plan only: no folder, no checks of files
    pipe.preset, pipe.tasks = target, tuple(target.demos)
    pipe.has_avid = avid
    pipe.shard = (0, 1)
    from ht_service.evidence.presets import AUDIOSET_VARIANTS

    pipe.variants = tuple(target.variants) + (AUDIOSET_VARIANTS if avid else ())
    pipe.reference = next(
        (v for v in ("avid", "avid_id", "scratch") if v in pipe.variants), "vision_only"
    )
    pipe.mlp_variant = {"avid": "mlp_fusion", "avid_id": "mlp_id"}.get(pipe.reference)
    steps = u["steps_per_episode"]
    n_eps = sum(target.max_demos(t) + target.tsne_episodes_per_setting for t in pipe.tasks)
    demos_s = 2 * len(pipe.tasks) * u["demo_startup_s"] + n_eps * u["demo_s_per_episode"]
    default_epochs = TINY_DEFAULT_EPOCHS if target.model_config == "tiny" else PAPER_DEFAULT_EPOCHS
    epochs = target.epochs or default_epochs
    train_s = 0.0
    items = pipe.run_items()
    for item in items:
        n_train = (1 - VAL_FRACTION) * target.n_demos(item.task, item.data_pct) * steps
        train_s += u["train_overhead_s"] + u["train_overhead_s_per_sample"] * n_train
        train_s += epochs * n_train / step_stride * u["train_epoch_s_per_sample"]
    byola_epochs = target.byola_epochs or 2
    byola_s = 0.0
    if "byola" in pipe.variants:
        for task in pipe.tasks:
            windows = target.n_demos(task) * steps / target.byola_window_stride
            byola_s += u["byola_startup_s"] + u["byola_s_per_window_epoch"] * windows * byola_epochs
    avid_s = 0.0
    if any(v in pipe.variants for v in ("avid_id", "frozen_id", "mlp_id")):
        args = list(target.avid_args)
        stride = int(args[args.index("--clip-stride") + 1]) if "--clip-stride" in args else 10
        avid_epochs = target.avid_epochs or 4
        for task in pipe.tasks:
            clips = (1 - VAL_FRACTION) * target.n_demos(task) * steps / stride
            avid_s += u["avid_s_per_clip_epoch"] * clips * avid_epochs
    keys = pipe.eval_keys()
    bundles = {k.run for k in keys}
    sim_s = sum(target.duration_s or TASK_LIMIT_S[k.task] for k in keys)
    eval_s = len(bundles) * u["serve_start_s"] + sim_s * u["rollout_s_per_sim_s"]
    export_s = len(items) * u["export_s"]
    tsne_s = len(pipe.tasks) * u["tsne_s"]
    n_brackets = 2 * len(pipe.tasks) * len(target.settings) * len(target.seeds)
    brackets_s = n_brackets * target.rollouts_per_seed * u["bracket_s"]
    stages = {
        "demos": demos_s,
        "byola": byola_s,
        "avid": avid_s,
        "train": train_s,
        "export": export_s,
        "eval": eval_s,
        "brackets": brackets_s,
        "tsne": tsne_s,
        "report": 10.0,
    }
    return {
        "target": target.name,
        "measured_in": str(out),
        "unit_costs": u,
        "counts": {
            "demo_episodes": n_eps,
            "models": len(items),
            "epochs_max": epochs,
            "train_step_stride": step_stride,
            "rollouts": len(keys),
            "simulated_s_max": sim_s,
        },
        "stages_s": {k: round(v, 1) for k, v in stages.items()},
        "total_s": round(sum(stages.values()), 1),
        "total_min": round(sum(stages.values()) / 60, 1),
    }
