"""The report of an evidence run: results.md with PNG plots, and the raw per-rollout data beside
it (rollouts.jsonl, rollouts.csv, summary.json), all computed from OUT's recorded files only.

Every number in the report comes from `rollouts.jsonl` (one line per closed-loop rollout),
`timings.jsonl` and `plan.json` of one run of `ht evidence run`; the paper's Table I is printed
beside it for comparison and is the only number that does not.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from ht_service.evidence.pipeline import BRACKETS, FAILURES, ROLLOUTS, TIMINGS, read_jsonl
from ht_service.evidence.stats import Z95, mean_std, seed_spread, wilson_interval

__all__ = [
    "PAPER_TABLE_I",
    "Cell",
    "cell",
    "claim_check",
    "diff_interval",
    "load_run",
    "write_report",
]

# The paper's Table I (Mejia, Dean, Hellebrekers, Gupta, ICRA 2024): success %, and reward where
# it reports one (docs/results.md prints it beside the simulated run).
PAPER_TASKS = ("flipping", "scooping", "zipping")
PAPER_TABLE_I = {
    "avid": {"label": "Ours (AVID)", "success": (50.0, 78.1, 88.9), "reward": (None, 15.4, 8.9)},
    "byola": {"label": "BYOL-A", "success": (25.0, 25.0, 66.7), "reward": (None, 2.3, 3.8)},
    "scratch": {"label": "Scratch", "success": (15.4, 50.0, 72.2), "reward": (None, 7.7, 6.9)},
    "vision_only": {
        "label": "Vision-Only",
        "success": (0.0, 28.1, 44.4),
        "reward": (None, 2.5, 4.4),
    },
}
# The simulated tasks are patterned on the paper's first two (docs/sim.md).
SIM_TO_PAPER = {"spatula": "flipping", "spoon": "scooping", "zipper": "zipping"}
VARIANT_ORDER = ("vision_only", "scratch", "byola", "mlp_fusion", "avid", "frozen_audio")
AUDIO_VARIANTS = ("scratch", "byola", "mlp_fusion", "avid", "frozen_audio")


class Cell(dict):
    """Aggregated rollouts of one group: n, successes, rate, Wilson CI, seed spread, reward."""


def cell(records: Sequence[dict[str, Any]]) -> Cell:
    """Aggregate rollout records (each with `success`, `reward`, `seed`)."""
    if not records:
        raise ValueError("cell needs at least one rollout record")
    n = len(records)
    k = sum(bool(r["success"]) for r in records)
    lo, hi = wilson_interval(k, n)
    by_seed: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        by_seed[int(r["seed"])].append(r)
    spread = seed_spread({s: [bool(r["success"]) for r in rs] for s, rs in by_seed.items()})
    seed_rewards = [sum(float(r["reward"]) for r in rs) / len(rs) for rs in by_seed.values()]
    rew_mean, rew_seed_std = mean_std(seed_rewards)
    all_rewards = [float(r["reward"]) for r in records]
    return Cell(
        n=n,
        successes=k,
        success_rate=k / n,
        ci95=(lo, hi),
        seeds=spread["seeds"],
        seed_mean=spread["mean"],
        seed_std=spread["std"],
        per_seed={s: sum(bool(r["success"]) for r in rs) / len(rs) for s, rs in by_seed.items()},
        reward_mean=sum(all_rewards) / n,
        reward_seed_mean=rew_mean,
        reward_seed_std=rew_seed_std,
        reward_sd=mean_std(all_rewards)[1],
    )


def diff_interval(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> tuple[float, float]:
    """Newcombe's hybrid score interval (method 10) for p1 - p2, built from the two Wilson
    intervals: the interval the report uses to say whether one variant beats another."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    lo = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    hi = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return max(-1.0, lo), min(1.0, hi)


# -- loading -------------------------------------------------------------------------------------
def load_run(out: str | Path) -> dict[str, Any]:
    """plan.json, rollouts, timings and failures of an evidence OUT folder."""
    o = Path(out)
    plan_path = o / "plan.json"
    if not plan_path.is_file():
        raise FileNotFoundError(f"{o} is not an evidence run folder (no plan.json)")
    plan = json.loads(plan_path.read_text())
    return {
        "out": o,
        "plan": plan,
        "rollouts": [r for r in read_jsonl(o / ROLLOUTS) if "task" in r and "success" in r],
        "timings": read_jsonl(o / TIMINGS),
        "failures": read_jsonl(o / FAILURES),
        "brackets": [r for r in read_jsonl(o / BRACKETS) if "bracket" in r and "success" in r],
    }


def _eval_seed(preset: dict[str, Any], seed: int, k: int) -> int:
    return int(preset["eval_seed_base"]) + 1000 * int(seed) + int(k)


def _main_records(run: dict[str, Any]) -> list[dict[str, Any]]:
    """The main comparison: 100 % data, the main h, no added latency, the main rollout seeds."""
    pre = run["plan"]["preset"]
    allowed = {
        (s, _eval_seed(pre, s, k)) for s in pre["seeds"] for k in range(pre["rollouts_per_seed"])
    }
    return [
        r
        for r in run["rollouts"]
        if r["data_pct"] == 100
        and r["h"] == pre["main_h"]
        and r["added_latency_ms"] == 0
        and (r["seed"], r["rollout_seed"]) in allowed
    ]


def _ablation_records(run: dict[str, Any]) -> list[dict[str, Any]]:
    pre = run["plan"]["preset"]
    tasks = pre["ablation_tasks"] or run["plan"]["tasks"]
    allowed = {
        (s, _eval_seed(pre, s, k))
        for s in pre["ablation_seeds"]
        for k in range(pre["ablation_rollouts_per_seed"])
    }
    return [
        r
        for r in run["rollouts"]
        if r["task"] in tasks
        and r["setting"] in pre["ablation_settings"]
        and (r["seed"], r["rollout_seed"]) in allowed
    ]


def _group(records: Iterable[dict[str, Any]], keys: Sequence[str]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def _variants(plan: dict[str, Any]) -> list[str]:
    return [v for v in VARIANT_ORDER if v in plan["variants"]]


# -- the claim -----------------------------------------------------------------------------------
def claim_check(main: Sequence[dict[str, Any]], variants: Sequence[str]) -> list[dict[str, Any]]:
    """Per task and setting: each audio variant's success minus vision-only's, with Newcombe's
    95 % interval, and a verdict the report prints as it is."""
    out = []
    groups = _group(main, ("task", "setting", "variant"))
    for task, setting in sorted({(t, s) for t, s, _ in groups}):
        vo = groups.get((task, setting, "vision_only"))
        if not vo:
            continue
        kv, nv = sum(r["success"] for r in vo), len(vo)
        rows = []
        for v in variants:
            rs = groups.get((task, setting, v))
            if v == "vision_only" or not rs:
                continue
            ka, na = sum(r["success"] for r in rs), len(rs)
            lo, hi = diff_interval(ka, na, kv, nv)
            rows.append({"variant": v, "diff": ka / na - kv / nv, "ci95": (lo, hi), "n": na})
        if not rows:
            continue
        best = max(rows, key=lambda x: x["diff"])
        if kv == 0 and all(r["diff"] == 0 for r in rows):
            verdict = (
                "no policy succeeded in this cell, with or without audio: the comparison says "
                "nothing here"
            )
        elif best["ci95"][0] > 0:
            verdict = (
                f"audio helps: {best['variant']} beats vision-only by "
                f"{100 * best['diff']:+.1f} points, 95 % interval above zero"
            )
        elif best["diff"] <= 0:
            verdict = (
                "no audio variant beats vision-only here: either the task leaks the hidden "
                "contact to the camera (change the task, not the metric) or the policies did "
                "not learn to use the audio at this training budget"
            )
        else:
            verdict = (
                f"inconclusive: best audio variant {best['variant']} is "
                f"{100 * best['diff']:+.1f} points above vision-only, but the 95 % interval "
                "includes zero at this number of rollouts"
            )
        out.append(
            {
                "task": task,
                "setting": setting,
                "vision_only": kv / nv,
                "rows": rows,
                "verdict": verdict,
            }
        )
    return out


# -- formatting ----------------------------------------------------------------------------------
def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _fmt_cell(c: Cell) -> str:
    lo, hi = c["ci95"]
    return f"{_pct(c['success_rate'])} [{_pct(lo)}, {_pct(hi)}]"


def _fmt_vs_main(c: Cell, main: Cell | None, is_main: bool) -> str:
    """An ablation row against the main-setting row: success difference in points with
    Newcombe's 95 % interval, starred when the interval excludes zero."""
    if is_main:
        return "(main)"
    if main is None:
        return "-"
    lo, hi = diff_interval(c["successes"], c["n"], main["successes"], main["n"])
    d = c["success_rate"] - main["success_rate"]
    star = "*" if lo > 0 or hi < 0 else ""
    return f"{100 * d:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]{star}"


def _fmt_seed(c: Cell) -> str:
    if c["seeds"] < 2:
        return f"{_pct(c['seed_mean'])} (1 seed)"
    return f"{_pct(c['seed_mean'])} ± {_pct(c['seed_std'])}"


def _md_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


# -- plots ---------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_main(cells: dict[tuple, Cell], tasks, settings, variants, path: Path, what: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.8 * len(tasks), 3.8), squeeze=False)
    width = 0.8 / max(1, len(variants))
    for ax, task in zip(axes[0], tasks, strict=True):
        for j, v in enumerate(variants):
            xs, ys, err_lo, err_hi, dots = [], [], [], [], []
            for i, st in enumerate(settings):
                c = cells.get((task, st, v))
                if c is None:
                    continue
                x = i + (j - (len(variants) - 1) / 2) * width
                xs.append(x)
                if what == "success":
                    y = 100 * c["success_rate"]
                    err_lo.append(y - 100 * c["ci95"][0])
                    err_hi.append(100 * c["ci95"][1] - y)
                    dots += [(x, 100 * p) for p in c["per_seed"].values()]
                else:
                    y = c["reward_seed_mean"]
                    err_lo.append(c["reward_seed_std"])
                    err_hi.append(c["reward_seed_std"])
                ys.append(y)
            if xs:
                ax.bar(xs, ys, width * 0.9, label=v, yerr=[err_lo, err_hi], capsize=3)
            if dots:
                ax.scatter(*zip(*dots, strict=True), s=10, color="k", zorder=3)
        ax.set_xticks(range(len(settings)), [f"{s} visuals" for s in settings])
        ax.set_title(task)
        if what == "success":
            ax.set_ylim(0, 105)
            ax.set_ylabel("success % (95 % Wilson CI; dots: seeds)")
        else:
            ax.set_ylim(0, 1.05)
            ax.set_ylabel("mean reward (± std over seeds)")
    axes[0][0].legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_ablations(grid: list[list[tuple[str, list[tuple[str, Cell]]]]], path: Path) -> None:
    """One row of panels per task, one panel per ablation."""
    plt = _plt()
    ncols = max(len(row) for row in grid)
    fig, axes = plt.subplots(
        len(grid), ncols, figsize=(3.6 * ncols, 3.2 * len(grid)), squeeze=False
    )
    for ax in axes.flat:
        ax.set_visible(False)
    for r, row in enumerate(grid):
        axes[r][0].set_ylabel("success % (95 % Wilson CI)")
        for c, panel in enumerate(row):
            _ablation_panel(axes[r][c], *panel)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ablation_panel(ax: Any, title: str, rows: list[tuple[str, Cell]]) -> None:
    ax.set_visible(True)
    labels = [lab for lab, _ in rows]
    ys = [100 * c["success_rate"] for _, c in rows]
    lo = [y - 100 * c["ci95"][0] for y, (_, c) in zip(ys, rows, strict=True)]
    hi = [100 * c["ci95"][1] - y for y, (_, c) in zip(ys, rows, strict=True)]
    ax.bar(range(len(rows)), ys, 0.6, yerr=[lo, hi], capsize=3, color="tab:blue")
    ax.set_xticks(range(len(rows)), labels, fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)


# -- the report ----------------------------------------------------------------------------------
DIFFERENCES = """\
- **Tasks.** The paper's three real tasks (flipping, scooping, zipping) become two simulated
  ones patterned on the first two (docs/sim.md): `spatula` (slide under a pancake on a pan floor
  of hidden height ~ flipping) and `spoon` (push to the bottom of a bowl of hidden depth and
  scoop ~ scooping). There is no zipping analogue, so the paper's third column has no simulated
  counterpart. The hidden height is invisible to the fixed camera by construction (tested in
  tests/test_sim.py), which is the paper's premise made exact.
- **Audio.** Contact audio is synthesised from the simulator's contact forces and slip speeds
  (impacts, friction noise, piezo strain, motor hum, sensor noise, 4 channels, 32 kHz uint16 from
  a biased ADC), not recorded by piezo microphones; it is cleaner than real recordings.
- **Pretrained encoders.** No machine here can download the public AVID and R3M checkpoints, so
  unless `--encoders` names a converted file (paper preset only), every encoder starts from
  random weights: `avid` ("Ours") and `frozen_audio` are then not trained, the vision encoder is
  not R3M, and the paper's central comparison (AVID-pretrained vs scratch vs BYOL-A) cannot be
  made. What can be tested is the first half of the claim: audio vs vision-only where contact is
  hidden from the camera. The reference variant of the ablations is then `scratch`.
- **Model size and recipe (compact / smoke).** The CPU presets train `ModelConfig.tiny()` (same
  topology, narrow layers, 64-pixel crops, about 0.3 M parameters) for a few epochs, not the
  20 M-parameter network for up to 100 epochs; BYOL-A pre-training runs a few epochs of the tiny
  encoder instead of 100 epochs at batch 1024. The `paper` preset restores both (GPU machine).
- **Camera.** Rendered at the preset's size (96 x 128 in compact) instead of 480 x 640, which
  the tiny model's 72/64-pixel preprocessing would discard anyway.
- **Evaluation.** Rollouts run in simulated time (the simulation waits for each reply from the
  real server, so results do not depend on this machine's speed); the serving-latency ablation
  adds latency in simulated time. The paper's numbers are from trials on a real robot."""


def _run_differences(plan: dict[str, Any]) -> list[str]:
    """The differences that depend on this run's preset."""
    pre = plan["preset"]
    out = []
    epochs = pre["epochs"] or ("the config's default" if pre["model_config"] == "tiny" else 100)
    out.append(
        f"- **This run's budget.** Model config `{pre['model_config']}`, at most {epochs} "
        f"epoch(s), {len(pre['seeds'])} training seed(s), {pre['rollouts_per_seed']} rollout(s) "
        "per seed and cell."
    )
    wanted, applied = pre.get("train_step_stride", 1), plan.get("train_step_stride_applied", 1)
    if wanted > 1 and applied == 1:
        out.append(
            f"- **Training on every step.** The preset asks for every {wanted}th control step, "
            "but `ht train` has no --step-stride option yet, so every step was used (slower, "
            "same samples as the paper)."
        )
    if pre["duration_s"]:
        out.append(
            f"- **Short rollouts.** Episodes were cut at {pre['duration_s']} s (the tasks allow "
            "14 s), too short for any policy to finish the task: success is 0 by construction."
        )
    out.append("")
    return out


def _timing_table(timings: list[dict[str, Any]], rollouts: list[dict[str, Any]]) -> list[list[Any]]:
    by_stage: dict[str, list[float]] = defaultdict(list)
    by_stage["eval"] = [float(r["wall_s"]) for r in rollouts if r.get("wall_s") is not None]
    stage_total: dict[str, float] = {}
    for t in timings:
        if t.get("stage") == "stage":
            stage_total[t["name"]] = stage_total.get(t["name"], 0.0) + float(t["wall_s"])
        else:
            by_stage[t["stage"]].append(float(t["wall_s"]))
    rows = []
    for stage in ("demos", "byola", "train", "export", "serve_start", "eval", "brackets", "tsne"):
        items = by_stage.get(stage, [])
        total = stage_total.get(stage)
        if not items and total is None:
            continue
        mean = f"{sum(items) / len(items):.1f}" if items else "-"
        rows.append([stage, len(items) or "-", mean, f"{total:.0f}" if total is not None else "-"])
    if stage_total:
        total = sum(stage_total.values())
        rows.append(["**all stages**", "-", "-", f"**{total:.0f}** ({total / 60:.1f} min)"])
    return rows


def write_report(
    out: str | Path,
    *,
    report_md: str | Path | None = None,
    title_note: str | None = None,
) -> Path:
    """Write OUT/report/results.md (or `report_md`) with its plots and data in a folder named
    after it (`results/`). Returns the markdown path."""
    run = load_run(out)
    plan, pre = run["plan"], run["plan"]["preset"]
    md_path = Path(report_md) if report_md is not None else run["out"] / "report" / "results.md"
    assets = md_path.parent / md_path.stem
    assets.mkdir(parents=True, exist_ok=True)
    rel = assets.name
    tasks = [t for t in plan["tasks"]]
    settings = list(pre["settings"])
    variants = _variants(plan)
    main = _main_records(run)
    main_cells = {k: cell(rs) for k, rs in _group(main, ("task", "setting", "variant")).items()}
    summary: dict[str, Any] = {"preset": pre["name"], "main": [], "ablations": {}}
    for (task, st, v), c in sorted(main_cells.items()):
        summary["main"].append({"task": task, "setting": st, "variant": v, **_jsonable(c)})

    lines: list[str] = []
    name = pre["name"]
    lines.append(f"# Results: the paper's comparison in simulation (preset `{name}`)")
    lines.append("")
    lines.append(
        f"Generated by `ht evidence report` from the run in `{run['out'].name}/` "
        f"on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. "
        "Every number below comes from that run's recorded rollouts "
        f"(`{rel}/rollouts.jsonl`, `{rel}/rollouts.csv`), except the paper's Table I."
    )
    lines.append("")
    if name == "smoke":
        lines.append(
            "> **This is the `smoke` preset: a pipeline check, not evidence.** One training "
            "seed, a handful of demonstrations, one epoch of the tiny model, one or two "
            "rollouts of a few seconds per cell. The numbers only show that every stage ran "
            "end to end through the real service; they say nothing about the paper's claim. "
            "Run `ht evidence run --preset compact` (or `paper` on a GPU machine) for that."
        )
        lines.append("")
    if title_note:
        lines += [f"> {title_note}", ""]
    lines.append("## Setup")
    lines.append("")
    seeds = ", ".join(str(s) for s in pre["seeds"])
    demo_counts = ", ".join(f"{t} {pre['demos'][t]}" for t in tasks)
    lines += [
        f"- tasks: {', '.join(tasks)}; demonstrations (100 %): {demo_counts}",
        f"- variants: {', '.join(variants)} (reference for ablations: "
        f"`{plan['reference_variant']}`); AVID weights: {'yes' if plan['avid_weights'] else 'no'}",
        f"- model config `{pre['model_config']}`, epochs {pre['epochs'] or 'default'}, "
        f"batch {pre['batch_size'] or 'default'}; training seeds {seeds}",
        f"- rollouts per task, setting and variant: {pre['rollouts_per_seed']} per seed x "
        f"{len(pre['seeds'])} seeds; render {pre['render'][0]} x {pre['render'][1]}; "
        f"h = {pre['main_h']}; episode length "
        + (f"capped at {pre['duration_s']} s" if pre["duration_s"] else "the task's limit"),
        f"- rollouts recorded: {len(run['rollouts'])} (main comparison: {len(main)})",
        "",
    ]

    lines.append("## Success and reward per task, setting and variant")
    lines.append("")
    lines.append(
        "Success % over all rollouts of the cell with its 95 % Wilson interval; 'seeds' is the "
        "mean ± standard deviation of the per-seed success rates (the spread over training "
        "runs); reward is the task's reward in [0, 1] (docs/sim.md), mean ± std over seeds."
    )
    lines.append("")
    if run["brackets"]:
        lines.append(
            "The rows *oracle (scripted)* and *blind (scripted)* are the brackets "
            "(`client.sim.brackets`, docs/sim.md), on the same rollout seeds: the expert's motion "
            "stopped on the decoded audio alone, and the expert's motion for a mid-range guess of "
            "the hidden height, both through the task's safety layer."
        )
        lines.append("")
    bracket_cells = {
        k: cell(rs) for k, rs in _group(run["brackets"], ("task", "setting", "bracket")).items()
    }
    for (task, st, b), c in sorted(bracket_cells.items()):
        summary.setdefault("brackets", []).append(
            {"task": task, "setting": st, "bracket": b, **_jsonable(c)}
        )
    rows = []
    for task in tasks:
        for st in settings:
            for v in variants:
                c = main_cells.get((task, st, v))
                if c is None:
                    rows.append([task, st, v, 0, "-", "-", "-"])
                    continue
                rew = f"{c['reward_seed_mean']:.3f} ± {c['reward_seed_std']:.3f}"
                rows.append(
                    [task, st, v, c["n"], _fmt_cell(c), _fmt_seed(c), rew]
                )  # fmt: skip
            for b in ("oracle", "blind"):
                c = bracket_cells.get((task, st, b))
                if c is not None:
                    rew = f"{c['reward_mean']:.3f}"
                    rows.append([task, st, f"*{b} (scripted)*", c["n"], _fmt_cell(c), "-", rew])
    header = ["task", "visuals", "variant", "rollouts", "success % [95 % CI]", "seeds", "reward"]
    lines.append(_md_table(header, rows))
    lines.append("")
    if main_cells:
        _plot_main(main_cells, tasks, settings, variants, assets / "success.png", "success")
        _plot_main(main_cells, tasks, settings, variants, assets / "reward.png", "reward")
        lines += [f"![success]({rel}/success.png)", "", f"![reward]({rel}/reward.png)", ""]

    lines.append("## The paper's Table I beside it")
    lines.append("")
    lines.append(
        "Success % (the paper's real-robot trials) next to this run's success % in the *test* "
        "visual setting, per matching task. The paper's rewards use its own per-task scales; "
        "ours are in [0, 1] and are not comparable in magnitude."
    )
    lines.append("")
    sim_cols = [t for t in tasks if t in SIM_TO_PAPER]
    header = ["variant", *[f"paper {t}" for t in PAPER_TASKS]]
    header += [f"sim {t} ({SIM_TO_PAPER[t]}-like), test" for t in sim_cols]
    rows = []
    for v in ("avid", "byola", "scratch", "vision_only", "mlp_fusion", "frozen_audio"):
        paper = PAPER_TABLE_I.get(v)
        row = [paper["label"] if paper else v]
        row += [f"{x:.1f}" for x in paper["success"]] if paper else ["-"] * 3
        for t in sim_cols:
            c = main_cells.get((t, "test", v))
            row.append(_fmt_cell(c) if c else "not run")
        rows.append(row)
    lines.append(_md_table(header, rows))
    lines.append("")
    lines.append(
        "Paper rewards (scooping / zipping): Ours 15.4 / 8.9, BYOL-A 2.3 / 3.8, "
        "Scratch 7.7 / 6.9, Vision-Only 2.5 / 4.4."
    )
    lines.append("")

    lines.append("## Does the simulated task test the claim?")
    lines.append("")
    lines.append(
        "Each audio variant's success minus vision-only's on the same rollout seeds, with "
        "Newcombe's 95 % interval for a difference of proportions."
    )
    lines.append("")
    checks = claim_check(main, variants)
    summary["claim"] = checks
    for chk in checks:
        diffs = "; ".join(
            f"{r['variant']} {100 * r['diff']:+.1f} [{100 * r['ci95'][0]:+.1f}, "
            f"{100 * r['ci95'][1]:+.1f}]"
            for r in chk["rows"]
        )
        lines.append(f"- **{chk['task']}, {chk['setting']} visuals**: {diffs}. {chk['verdict']}.")
    if not checks:
        lines.append("- no vision-only rollouts recorded: the check could not be made.")
    lines.append("")

    lines.append("## Ablations")
    lines.append("")
    abl = _ablation_records(run)
    ref = plan["reference_variant"]
    abl_tasks = pre["ablation_tasks"] or tasks
    lines.append(
        f"On the reference variant `{ref}`, tasks {', '.join(abl_tasks)}, visuals "
        f"{', '.join(pre['ablation_settings'])}, training seeds "
        f"{', '.join(str(s) for s in pre['ablation_seeds'])}, "
        f"{pre['ablation_rollouts_per_seed']} rollouts per seed; each row changes one thing "
        f"from the main setting (100 % data, transformer fusion, h = {pre['main_h']}, no added "
        "latency). Success % [95 % Wilson CI] (mean reward)."
    )
    lines.append("")
    grid: list[list[tuple[str, list[tuple[str, Cell]]]]] = []
    dims = [
        ("data size", "data_pct", pre["data_pcts"], lambda x: f"{x} %"),
        ("executed steps h", "h", pre["h_values"], lambda x: f"h={x}"),
        ("added serving latency", "added_latency_ms", pre["latencies_ms"], lambda x: f"+{x} ms"),
    ]
    base = {"data_pct": 100, "h": pre["main_h"], "added_latency_ms": 0}
    for task in abl_tasks:
        trs = [r for r in abl if r["task"] == task]
        table_rows = []
        panels: list[tuple[str, list[tuple[str, Cell]]]] = []
        main_rs = [r for r in trs if r["variant"] == ref and all(r[k] == base[k] for k in base)]
        main_cell = cell(main_rs) if main_rs else None
        for title, key, values, fmt in dims:
            plot_rows = []
            for val in values:
                want = {**base, key: val}
                rs = [r for r in trs if r["variant"] == ref and all(r[k] == want[k] for k in base)]
                if not rs:
                    table_rows.append([title, fmt(val), 0, "-", "-", "-"])
                    continue
                c = cell(rs)
                table_rows.append(
                    [title, fmt(val), c["n"], _fmt_cell(c), f"{c['reward_mean']:.3f}",
                     _fmt_vs_main(c, main_cell, val == base[key])]
                )  # fmt: skip
                plot_rows.append((fmt(val), c))
                summary["ablations"].setdefault(task, []).append(
                    {"ablation": key, "value": val, **_jsonable(c)}
                )
            if plot_rows:
                panels.append((f"{task}: {title}", plot_rows))
        plot_rows = []
        for v, label in ((ref, "transformer"), ("mlp_fusion", "MLP")):
            rs = [r for r in trs if r["variant"] == v and all(r[k] == base[k] for k in base)]
            if v == "mlp_fusion" and ref != "avid":
                label = "MLP (scratch audio)"
            if not rs:
                table_rows.append(["fusion", label, 0, "-", "-", "-"])
                continue
            c = cell(rs)
            table_rows.append(
                ["fusion", label, c["n"], _fmt_cell(c), f"{c['reward_mean']:.3f}",
                 _fmt_vs_main(c, main_cell, v == ref)]
            )  # fmt: skip
            plot_rows.append((label, c))
            summary["ablations"].setdefault(task, []).append(
                {"ablation": "fusion", "value": v, **_jsonable(c)}
            )
        if plot_rows:
            panels.append((f"{task}: fusion", plot_rows))
        if panels:
            grid.append(panels)
        lines.append(f"### {task}")
        lines.append("")
        lines.append(
            _md_table(
                ["ablation", "value", "rollouts", "success %", "reward", "vs main [95 % CI]"],
                table_rows,
            )
        )
        lines.append("")
        resolved = [f"{r[0]} {r[1]}" for r in table_rows if r[5].endswith("*")]
        lines.append(
            "'vs main' is the row's success minus the main setting's, in points, with "
            "Newcombe's 95 % interval; * marks an interval that excludes zero. "
            + (
                f"Resolved at this number of rollouts: {', '.join(resolved)}."
                if resolved
                else "No difference is resolved at this number of rollouts."
            )
            + (
                " With one training seed the interval covers the rollouts' noise only, not the "
                "spread between training runs (the main table's 'seeds' column shows that spread)."
                if len(pre["ablation_seeds"]) == 1
                else ""
            )
        )
        lines.append("")
    if grid:
        _plot_ablations(grid, assets / "ablations.png")
        lines += [f"![ablations]({rel}/ablations.png)", ""]

    lines.append("## t-SNE of the fused embeddings")
    lines.append("")
    tsne_dir = run["out"] / "tsne"
    pngs = sorted(tsne_dir.glob("*.png")) if tsne_dir.is_dir() else []
    if pngs:
        lines.append(
            f"`ht policy tsne` on the `{ref}` model (seed {pre['seeds'][0]}) of each task, over "
            f"expert episodes in both visual settings ({pre['tsne_episodes_per_setting']} each, "
            f"every {pre['tsne_stride']}th step): one colour per setting, light to dark over time."
        )
        lines.append("")
        for png in pngs:
            shutil.copyfile(png, assets / f"tsne_{png.name}")
            lines += [f"![t-SNE {png.stem}]({rel}/tsne_{png.name})", ""]
    else:
        lines += ["No t-SNE figure in this run (the tsne stage did not run or failed).", ""]

    lines.append("## Stage timings of this run")
    lines.append("")
    trows = _timing_table(run["timings"], run["rollouts"])
    if trows:
        lines.append(
            _md_table(
                ["stage", "items (eval: rollouts)", "mean s per item", "stage total s"], trows
            )
        )
    runs = [t for t in run["timings"] if t.get("stage") == "run"]
    if runs:
        total = sum(float(t["wall_s"]) for t in runs)
        lines.append("")
        lines.append(
            f"End to end: {total / 60:.1f} min of `ht evidence run` in {len(runs)} "
            f"invocation(s) (stages {', '.join(sorted({t['name'] for t in runs}))}), the "
            "report not included."
        )
    rwall = [float(r["wall_s"]) for r in run["rollouts"] if r.get("wall_s") is not None]
    rsim = [float(r["sim_time_s"]) for r in run["rollouts"] if r.get("sim_time_s") is not None]
    if rwall and rsim and sum(rsim) > 0:
        lines.append("")
        lines.append(
            f"Rollouts: {len(rwall)} took {sum(rwall):.0f} s of wall time for "
            f"{sum(rsim):.0f} s of simulated time ({sum(rwall) / sum(rsim):.2f} s per simulated "
            "second, server and client on this machine)."
        )
    lines.append("")
    if name == "smoke":
        lines += _estimate_section(run["out"])
    if run["failures"]:
        lines.append("## Failures during the run")
        lines.append("")
        for f in run["failures"]:
            err = str(f.get("error", "")).strip().splitlines()
            lines.append(f"- {f.get('stage')} {f.get('name')}: {err[-1] if err else ''}")
        lines.append("")

    lines.append("## What differs from the paper and why")
    lines.append("")
    lines.append(DIFFERENCES.rstrip("\n"))
    lines += _run_differences(plan)

    lines.append("## Raw data")
    lines.append("")
    lines.append(
        f"- `{rel}/rollouts.jsonl`: one JSON object per rollout (task, variant, training seed, "
        "data %, visual setting, h, added latency, rollout seed, success, reward, executor and "
        "safety counters, median round trip, wall and simulated time, task metrics)"
    )
    lines.append(f"- `{rel}/rollouts.csv`: the same, flat")
    lines.append(f"- `{rel}/summary.json`: every aggregated cell of this report")
    lines.append("")
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text("\n".join(lines))
    _write_raw(run, assets)
    (assets / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
    return md_path


def _estimate_section(out: Path) -> list[str]:
    """What the compact preset would take on this machine, extrapolated from this run."""
    from ht_service.evidence.estimate import estimate
    from ht_service.evidence.presets import get_preset

    compact = get_preset("compact")
    cols: dict[str, dict[str, Any]] = {}
    for label, stride, basis in (
        ("wall, every step", 1, "wall"),
        ("wall, step stride 10", 10, "wall"),
        ("CPU, every step", 1, "cpu"),
        ("CPU, step stride 10", 10, "cpu"),
    ):
        try:
            cols[label] = estimate(out, compact, step_stride=stride, basis=basis)
        except Exception:  # an estimate must never cost the report
            continue
    if not cols:
        return ["(No compact estimate: no timings recorded in this run.)", ""]
    first = next(iter(cols.values()))
    rows = [
        [k, *(f"{e['stages_s'][k] / 60:.1f}" for e in cols.values())] for k in first["stages_s"]
    ]
    rows.append(["**total**", *(f"**{e['total_min']:.1f}**" for e in cols.values())])
    load = first["unit_costs"].get("mean_load1")
    load_text = f"{load:.1f}" if load is not None else "?"
    return [
        "## Compact preset: time extrapolated from this run",
        "",
        f"`ht evidence estimate` from this run's stage timings, for "
        f"{first['counts']['models']} models and {first['counts']['rollouts']} rollouts "
        "(upper bounds: full-length rollouts, maximum epochs), in minutes. *Wall*: as measured "
        f"here, on 2 cores shared with other jobs (mean 1-minute load average {load_text}, this "
        "run's own processes included). *CPU*: the CPU seconds the processes used (torch and "
        "the server use both cores at times, so it can exceed the wall time; it is what one "
        "otherwise idle core would need). 'Step stride 10' assumes `ht train` sampled every 10th "
        "control step (it does not offer that yet; docs/evidence.md).",
        "",
        _md_table(["stage", *cols], rows),
        "",
    ]


CSV_FIELDS = (
    "task", "variant", "seed", "data_pct", "setting", "h", "added_latency_ms", "rollout_seed",
    "success", "reward", "steps", "sim_time_s", "wall_s", "latency_p50_s", "executed",
    "dropped_due", "dropped_late", "starved_ticks", "stale_replies", "peak_force_n",
    "safety_interventions", "preset",
)  # fmt: skip


def _write_raw(run: dict[str, Any], assets: Path) -> None:
    with open(assets / "rollouts.jsonl", "w", encoding="utf-8") as f:
        for r in run["rollouts"]:
            f.write(json.dumps(r, sort_keys=True) + "\n")
    with open(assets / "rollouts.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in run["rollouts"]:
            w.writerow({k: r.get(k) for k in CSV_FIELDS})


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float):
        return round(x, 6)
    return x
