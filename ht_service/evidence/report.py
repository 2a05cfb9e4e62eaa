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

from ht_service.evidence.analysis import (
    cell_stats,
    control_contrasts,
    outcomes,
    pairs,
    primary_contrast,
    secondary_contrasts,
)
from ht_service.evidence.pipeline import (
    BRACKETS,
    FAILURES,
    ROLLOUTS,
    TIMINGS,
    EvalKey,
    read_jsonl,
)
from ht_service.evidence.plots import plot_ablations, plot_main
from ht_service.evidence.stats import holm as holm_adjust
from ht_service.evidence.stats import mean_std, paired_difference, seed_spread, wilson_interval

__all__ = [
    "PAPER_TABLE_I",
    "Cell",
    "cell",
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
# The simulated tasks are patterned on the paper's three (docs/sim.md).
SIM_TO_PAPER = {"spatula": "flipping", "spoon": "scooping", "zipper": "zipping"}
VARIANT_ORDER = (
    "vision_only", "scratch", "byola", "avid_id", "frozen_id", "mlp_id", "avid", "frozen_audio",
    "mlp_fusion",
)  # fmt: skip
AUDIO_VARIANTS = VARIANT_ORDER[1:]
# Table I's rows: the run's variant -> (label, the paper's row it corresponds to)
TABLE_ROWS = (
    ("avid_id", "Ours (in-domain AVID)", "avid"),
    ("avid", "Ours (AudioSet AVID)", "avid"),
    ("byola", "BYOL-A", "byola"),
    ("scratch", "Scratch", "scratch"),
    ("vision_only", "Vision-Only", "vision_only"),
    ("frozen_id", "Frozen (in-domain AVID)", None),
    ("frozen_audio", "Frozen (AudioSet AVID)", None),
    ("mlp_id", "MLP (in-domain AVID)", None),
    ("mlp_fusion", "MLP (AudioSet AVID)", None),
)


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


# -- loading -------------------------------------------------------------------------------------
def load_run(out: str | Path) -> dict[str, Any]:
    """plan.json, rollouts, timings and failures of an evidence OUT folder."""
    o = Path(out)
    plan_path = o / "plan.json"
    if not plan_path.is_file():
        raise FileNotFoundError(f"{o} is not an evidence run folder (no plan.json)")
    plan = json.loads(plan_path.read_text())
    rollouts = _first_per_key(
        (r for r in read_jsonl(o / ROLLOUTS) if "task" in r and "success" in r),
        lambda r: EvalKey.from_record(r),
    )
    brackets = _first_per_key(
        (r for r in read_jsonl(o / BRACKETS) if "bracket" in r and "success" in r),
        lambda r: (r["task"], r["setting"], r["bracket"], r["rollout_seed"]),
    )
    return {
        "out": o,
        "plan": plan,
        "rollouts": rollouts,
        "timings": read_jsonl(o / TIMINGS),
        "failures": read_jsonl(o / FAILURES),
        "brackets": brackets,
    }


def _first_per_key(records: Iterable[dict[str, Any]], key: Any) -> list[dict[str, Any]]:
    """One record per key, the first: an item two processes ran (an interrupted and resumed
    run, shards started over the same folder) counts once."""
    seen: set[Any] = set()
    out = []
    for r in records:
        k = key(r)
        if k not in seen:
            seen.add(k)
            out.append(r)
    return out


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
        if r.get("audio", "real") == "real"
        and r["data_pct"] == 100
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
        if r.get("audio", "real") == "real"
        and r["task"] in tasks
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


# -- formatting ----------------------------------------------------------------------------------
def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _fmt_cell(c: Cell) -> str:
    lo, hi = c["ci95"]
    return f"{_pct(c['success_rate'])} [{_pct(lo)}, {_pct(hi)}]"


def _fmt_vs_main(
    rows: Sequence[dict[str, Any]], main: Sequence[dict[str, Any]] | None, is_main: bool
) -> str:
    """An ablation row against the main-setting row on the same training and rollout seeds:
    the paired success difference in points with its bootstrap 95 % interval (seeds, then
    rollouts), starred when the interval excludes zero."""
    if is_main:
        return "(main)"
    pr = pairs(outcomes(rows), outcomes(main)) if main else {}
    if not pr:
        return "-"
    d = paired_difference([pr], seed=4)
    star = "*" if d["low"] > 0 or d["high"] < 0 else ""
    return f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]{star}"


def _fmt_h(c: dict[str, Any]) -> str:
    lo, hi = c["ci95"]
    return f"{_pct(c['rate'])} [{_pct(lo)}, {_pct(hi)}]"


def _fmt_per_seed(c: dict[str, Any]) -> str:
    return " ".join(f"{k}/{n}" for k, n in c["per_seed"].values())


def _fmt_diff(d: dict[str, Any], holm: bool = True) -> str:
    out = f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"
    return out + (f", p = {d['p']:.3f}" + (f" (Holm {d['p_holm']:.3f})" if holm else ""))


def _md_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


# -- sections ------------------------------------------------------------------------------------
def _verdict(d: dict[str, Any], a: str, b: str) -> str:
    if d["low"] > 0:
        return f"**{a} beats {b}**: the 95 % interval is above zero"
    if d["high"] < 0:
        return f"**{b} beats {a}**: the 95 % interval is below zero"
    return (
        f"**not resolved**: the 95 % interval includes zero, so this run cannot tell {a} from "
        f"{b} (the estimate's sign is not evidence)"
    )


def _pretraining_section(run: dict[str, Any], assets: Path, summary: dict[str, Any]) -> list[str]:
    """In-domain AVID's held-out audio -> video retrieval, per task (the pretraining's sanity
    check), from OUT/avid/<task>/training.json, copied beside the report."""
    recs = {}
    for task in run["plan"]["tasks"]:
        path = run["out"] / "avid" / task / "training.json"
        if path.is_file():
            recs[task] = json.loads(path.read_text())
    if not recs:
        return []
    (assets / "pretraining.json").write_text(json.dumps(_jsonable(recs), indent=2))
    summary["pretraining"] = recs
    out = [
        "## In-domain AVID pretraining",
        "",
        "`ht pretrain avid` on each task's 100 % demonstrations (their labels unused): held-out "
        "audio -> video retrieval among N clips of held-out episodes, before and after "
        f"training (`{assets.name}/pretraining.json`). Chance is 1/N (top-1) and 5/N (top-5).",
        "",
    ]
    rows = []
    for task, r in recs.items():
        before = (r.get("retrieval_before") or {}).get("audio_to_video") or {}
        after = (r.get("retrieval_after") or {}).get("audio_to_video") or {}

        def f(d: dict[str, Any], k: str) -> str:
            return f"{100 * d[k]:.1f}" if k in d else "-"

        rows.append(
            [
                task,
                r.get("n_train_episodes"),
                r.get("n_train_clips"),
                r.get("epochs_completed"),
                r.get("n_retrieval_clips"),
                f(before, "top1"),
                f(after, "top1"),
                f(after, "top5"),
                f(after, "chance_top1"),
                f(after, "chance_top5"),
            ]
        )
    out.append(
        _md_table(
            [
                "task",
                "episodes",
                "clips",
                "epochs",
                "held-out clips",
                "top-1 % before",
                "top-1 % after",
                "top-5 % after",
                "chance top-1 %",
                "chance top-5 %",
            ],
            rows,
        )
    )
    out.append("")
    return out


def _training_section(run: dict[str, Any], variants: Sequence[str], summary: dict) -> list[str]:
    """Each variant's best validation loss (the behaviour-cloning loss on held-out
    demonstration steps, `training.json`), mean ± std over training seeds, per task: what the
    models learned offline, beside what they did in closed loop."""
    recs: dict[tuple[str, str], list[float]] = defaultdict(list)
    for task in run["plan"]["tasks"]:
        for v in variants:
            for path in sorted((run["out"] / "runs" / task).glob(f"{v}-d100-s*/training.json")):
                loss = json.loads(path.read_text()).get("best_val_loss")
                if loss is not None:
                    recs[(task, v)].append(float(loss))
    if not recs:
        return []
    summary["val_loss"] = {f"{t}/{v}": ls for (t, v), ls in recs.items()}
    tasks = [t for t in run["plan"]["tasks"] if any(k[0] == t for k in recs)]
    rows = []
    for v in variants:
        row = [v]
        for t in tasks:
            ls = recs.get((t, v))
            if not ls:
                row.append("-")
                continue
            m, sd = mean_std(ls)
            row.append(f"{m:.4f} ± {sd:.4f} ({len(ls)})")
        rows.append(row)
    return [
        "## Offline: validation loss",
        "",
        "The best validation loss of each model (behaviour cloning on held-out demonstration "
        "steps, the trainer's own split), mean ± std over training seeds (count): what the "
        "variants learned offline, beside what they did in closed loop above.",
        "",
        _md_table(["variant", *tasks], rows),
        "",
    ]


def _contrast_sections(
    run: dict[str, Any],
    main: list[dict[str, Any]],
    variants: Sequence[str],
    ref: str,
    summary: dict[str, Any],
) -> list[str]:
    pre, plan = run["plan"]["preset"], run["plan"]
    reps = int(pre.get("bootstrap_reps", 10_000))
    primary = tuple(pre.get("primary") or ("avid_id", "vision_only", "test"))
    a, b, setting = primary
    tasks = plan["tasks"]
    out = ["## The primary contrast (fixed before the run)", ""]
    prim = primary_contrast(main, primary, tasks, reps)
    summary["primary"] = prim
    if prim is None:
        out += [
            f"`{a}` vs `{b}` on {setting} visuals: not computable, one of them has no "
            "rollouts on shared seeds in this run.",
            "",
        ]
    else:
        out += [
            f"`{a}` minus `{b}`, {setting} visuals, paired on the shared (training seed, rollout "
            f"seed) keys and pooled over {', '.join(prim['tasks'])} (each task resampled "
            f"separately; the estimate is the mean of the task differences): "
            f"**{100 * prim['diff']:+.1f} points [{100 * prim['low']:+.1f}, "
            f"{100 * prim['high']:+.1f}]**, two-sided bootstrap p = {prim['p']:.3f} "
            f"({prim['pairs']} pairs, {prim['seeds']} seed-task groups, {reps} resamples). "
            f"{_verdict(prim, a, b)}. This is the one contrast the preset fixed in advance "
            "(`Preset.primary`), so it is reported at the 95 % level without correction.",
            "",
        ]
    sec = secondary_contrasts(main, variants, ref, reps)
    pooled = []
    for versus in ("scratch", "byola"):
        for st in pre["settings"]:
            if versus in variants and ref != versus and (ref, versus, st) != primary:
                d = primary_contrast(main, (ref, versus, st), tasks, reps)
                if d is not None:
                    pooled.append(
                        {
                            "task": "all (pooled)",
                            "variant": ref,
                            "versus": versus,
                            **{
                                k: v
                                for k, v in d.items()
                                if k not in ("variant", "versus", "tasks")
                            },
                        }
                    )
    family = sec + pooled
    if family:
        adj = holm_adjust([r["p"] for r in family])
        for r, p in zip(family, adj, strict=True):
            r["p_holm"], r["resolved"] = p, p < 0.05
    summary["secondary"] = family
    out += [
        "## Secondary contrasts (Holm-corrected)",
        "",
        "Every audio variant minus vision-only, and the reference `" + ref + "` minus scratch "
        "and minus BYOL-A (per task, and pooled over tasks), each paired on shared seeds "
        "with the bootstrap's 95 % interval and two-sided p; the p values of this whole table "
        "are adjusted together with **Holm's step-down method** (family-wise error 5 %, no "
        "independence assumed). *Resolved* = Holm-adjusted p < 0.05.",
        "",
    ]
    rows = [
        [
            r["task"],
            r["setting"],
            f"{r['variant']} - {r['versus']}",
            f"{100 * r['diff']:+.1f} [{100 * r['low']:+.1f}, {100 * r['high']:+.1f}]",
            f"{r['p']:.3f}",
            f"{r['p_holm']:.3f}",
            "yes" if r["resolved"] else "no",
        ]
        for r in family
    ]
    if rows:
        out.append(
            _md_table(
                ["task", "visuals", "contrast", "points [95 %]", "p", "p (Holm)", "resolved"], rows
            )
        )
    else:
        out.append("No pair of variants shares rollouts in this run.")
    out.append("")
    return out


def _control_section(
    run: dict[str, Any],
    main: list[dict[str, Any]],
    ref: str,
    bracket_cells: dict[tuple, Cell],
    hcells: dict[tuple, dict[str, Any]],
    summary: dict[str, Any],
) -> list[str]:
    pre = run["plan"]["preset"]
    reps = int(pre.get("bootstrap_reps", 10_000))
    rows_c = control_contrasts(run["rollouts"], main, ref, reps)
    summary["controls"] = rows_c
    if not rows_c:
        return []
    out = [
        "## Audio controls: does the policy use the contact sound?",
        "",
        f"The reference variant `{ref}` rolled out with its own audio, with the audio of "
        "another expert episode in its place (*shuffled*: same task and visual setting, another "
        "hidden geometry, sample for sample), and with the contact terms of the synthesis set "
        "to zero (*no contact*: motor hum, room, knocks and noise unchanged), on the same "
        "training and rollout seeds; vision-only and the scripted brackets beside it. 'real - "
        "this' is the paired difference with its 95 % interval; the p values of the controls "
        "are Holm-adjusted as one family. A policy that hears the contact loses success under "
        "both controls; one that does not is unaffected.",
        "",
    ]
    rows = []
    for (task, st), group in _group(rows_c, ("task", "setting")).items():
        real = group[0]["real"]
        rows.append(
            [task, st, f"{ref}, real audio", real["n"], _fmt_h(real), _fmt_per_seed(real), "-"]
        )
        for r in group:
            c = r["controlled"]
            rows.append(
                [
                    task,
                    st,
                    f"{ref}, {r['control'].replace('_', ' ')}",
                    c["n"],
                    _fmt_h(c),
                    _fmt_per_seed(c),
                    _fmt_diff(r),
                ]
            )
        keys = {(s, rs) for r in group for s, rs in _keys(r)}
        vo = [
            x
            for x in main
            if x["task"] == task
            and x["setting"] == st
            and x["variant"] == "vision_only"
            and (int(x["seed"]), int(x["rollout_seed"])) in keys
        ]
        if vo:
            c = cell_stats(vo, reps)
            rows.append([task, st, "vision_only", c["n"], _fmt_h(c), _fmt_per_seed(c), "-"])
        for b in ("oracle", "blind"):
            bc = bracket_cells.get((task, st, b))
            if bc is not None:
                rows.append([task, st, f"*{b} (scripted)*", bc["n"], _fmt_cell(bc), "-", "-"])
    out.append(
        _md_table(
            [
                "task",
                "visuals",
                "condition",
                "rollouts",
                "success % [95 %]",
                "per seed",
                "real - this (points [95 %], p)",
            ],
            rows,
        )
    )
    out.append("")
    return out


def _keys(row: dict[str, Any]) -> list[tuple[int, int]]:
    return [(int(s), int(rs)) for s, rs in row.get("keys", [])]


def _latency_section(
    run: dict[str, Any], task: str, recs: list[dict[str, Any]], ref: str
) -> list[str]:
    """The added-latency ablation with what the executor did: executed and starved ticks,
    actions dropped as late, and the wall-clock round trips of the streaming client."""
    pre = run["plan"]["preset"]
    rows = []
    for lat in pre["latencies_ms"]:
        rs = [r for r in recs if r["added_latency_ms"] == lat]
        if not rs:
            continue
        ticks = [(r.get("executed") or 0) + (r.get("starved_ticks") or 0) for r in rs]
        total = max(1, sum(ticks))
        rtt = sorted(float(r["rtt_wall_p50_ms"]) for r in rs if r.get("rtt_wall_p50_ms"))
        rtt95 = sorted(float(r["rtt_wall_p95_ms"]) for r in rs if r.get("rtt_wall_p95_ms"))
        k = sum(bool(r["success"]) for r in rs)
        dropped = sum((r.get("dropped_due") or 0) + (r.get("dropped_late") or 0) for r in rs)
        rows.append(
            [
                f"+{lat} ms",
                len(rs),
                f"{100 * k / len(rs):.1f}",
                f"{100 * sum(r.get('executed') or 0 for r in rs) / total:.1f}",
                f"{100 * sum(r.get('starved_ticks') or 0 for r in rs) / total:.1f}",
                f"{dropped / len(rs):.1f}",
                f"{rtt[len(rtt) // 2]:.1f}" if rtt else "not recorded",
                f"{rtt95[len(rtt95) // 2]:.1f}" if rtt95 else "not recorded",
            ]
        )
    if not rows:
        return []
    horizon, h = _bundle_horizon(run, task, ref), int(pre["main_h"])
    dt = 1.0 / 30.0
    explain = ""
    if horizon:
        from client.executor import bridge_horizon, min_horizon

        parts = [
            f"+{lat} ms needs H >= {min_horizon(h, lat / 1000, dt)} to run at all and H >= "
            f"{bridge_horizon(h, lat / 1000, dt)} for the arm never to hold"
            for lat in pre["latencies_ms"]
            if lat
        ]
        explain = (
            f" The model predicts H = {horizon} actions per chunk and executes h = {h}: "
            + "; ".join(parts)
            + ". Below the second bound the chunk runs out before the next reply is visible and "
            "the executor holds the arm (starved ticks); below the first, every reply arrives "
            "with its fresh actions already past (dropped as late). So the added-latency rows "
            "measure first how long the arm stands still, and only then whether the policy "
            "copes with acting on older observations."
        )
    return [
        f"**{task}: serving latency in detail.** Added latency is applied in simulated time "
        "(the simulation still waits for each real reply); the wall-clock round trip of each "
        "request is the streaming client's own measurement on this machine (median over "
        "rollouts of each rollout's median and 95th percentile), and is the same in every row "
        "because the added latency is simulated." + explain,
        "",
        _md_table(
            [
                "added",
                "rollouts",
                "success %",
                "ticks executed %",
                "ticks starved %",
                "actions dropped / rollout",
                "wall RTT p50 ms",
                "wall RTT p95 ms",
            ],
            rows,
        ),
        "",
    ]


def _bundle_horizon(run: dict[str, Any], task: str, ref: str) -> int | None:
    for manifest in sorted((run["out"] / "bundles" / task).glob(f"{ref}-d100-s*/manifest.json")):
        try:
            return int(json.loads(manifest.read_text())["horizon"])
        except (KeyError, ValueError, OSError):
            continue
    return None


# -- the report ----------------------------------------------------------------------------------
DIFFERENCES = """\
- **Tasks.** The paper's three real tasks (flipping, scooping, zipping) become three simulated
  ones patterned on them (docs/sim.md): `spatula` (slide under a pancake on a pan floor of
  hidden height, lift and turn it ~ flipping), `spoon` (scoop grains from a bowl of hidden
  depth ~ scooping) and `zipper` (lower a tooth onto a rail of hidden height and drag the slider
  along it ~ zipping), on a simulated FR3 with the Franka Hand. The hidden height is invisible
  to the fixed camera at its real resolution by construction (tested), which is the paper's
  premise made exact.
- **Audio.** Contact audio is synthesised from the simulator's contact forces and slip speeds
  (impacts, friction noise, piezo strain, motor hum, room noise, knocks, sensor noise,
  4 channels, 32 kHz uint16 from a biased ADC), not recorded by piezo microphones; it is
  cleaner than real recordings.
- **Pretrained encoders.** No machine here can download the public AVID (AudioSet) and R3M
  checkpoints. "Ours" is therefore **in-domain AVID**: the same cross-modal instance
  discrimination objective (`ht pretrain avid`), trained on the task's own demonstrations
  without their labels, then fine-tuned in the policy (`avid_id`), frozen (`frozen_id`) or
  with MLP fusion (`mlp_id`). The AudioSet rows need `--encoders` with the converted
  checkpoint and the paper network (paper preset). The vision encoder is never R3M here; every
  variant shares that handicap.
- **Model size and recipe (CPU presets).** `ModelConfig.tiny()` (same topology, narrow layers,
  64-pixel crops, about 0.3 M parameters) for a few epochs on every 10th control step, not the
  20 M-parameter network for up to 100 epochs; BYOL-A and AVID pre-training run a few epochs of
  the tiny encoders. The `paper` preset restores them (GPU machine).
- **Camera.** Rendered at the preset's size (96 x 128 on CPU) instead of 480 x 640, which the
  tiny model's 72/64-pixel preprocessing would discard anyway.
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
            "up to 18 s), too short for any policy to finish the task: success is 0 by "
            "construction."
        )
    out.append("")
    return out


def _elapsed(rows: Iterable[dict[str, Any]]) -> float:
    """Wall seconds covered by timing rows: rows with a start time (`started`) count as
    intervals whose overlaps count once (shards running side by side), others add up."""
    spans, total = [], 0.0
    for t in rows:
        if t.get("started") is not None:
            spans.append((float(t["started"]), float(t["started"]) + float(t["wall_s"])))
        else:
            total += float(t["wall_s"])
    end = -math.inf
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def _timing_table(timings: list[dict[str, Any]], rollouts: list[dict[str, Any]]) -> list[list[Any]]:
    by_stage: dict[str, list[float]] = defaultdict(list)
    by_stage["eval"] = [float(r["wall_s"]) for r in rollouts if r.get("wall_s") is not None]
    stage_rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for t in timings:
        if t.get("stage") == "stage":
            stage_rows[t["name"]].append(t)
        else:
            by_stage[t["stage"]].append(float(t["wall_s"]))
    stage_total = {k: _elapsed(v) for k, v in stage_rows.items()}
    rows = []
    stages = ("demos", "play", "byola", "avid", "train", "export", "serve_start", "eval",
              "brackets", "tsne")  # fmt: skip
    for stage in stages:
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
    reps = int(pre.get("bootstrap_reps", 10_000))
    hcells = {
        k: cell_stats(rs, reps) for k, rs in _group(main, ("task", "setting", "variant")).items()
    }
    summary: dict[str, Any] = {"preset": pre["name"], "main": [], "ablations": {}}
    for (task, st, v), c in sorted(hcells.items()):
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
        "Success % is the mean of the per-seed success rates with its **hierarchical 95 % "
        "interval** (a bootstrap that resamples the training seeds, then the rollouts within "
        "each: the training run, not the rollout, is where most of the variance lives); "
        "'per seed' lists each training seed's successes / rollouts; reward is the task's "
        "reward in [0, 1] (docs/sim.md), the mean of the per-seed means."
    )
    lines.append("")
    if run["brackets"]:
        lines.append(
            "The rows *oracle (scripted)* and *blind (scripted)* are the brackets "
            "(`client.sim.brackets`, docs/sim.md), on the same rollout seeds: the expert's motion "
            "stopped on the decoded audio alone, and the expert's motion for a mid-range guess of "
            "the hidden height, both through the task's safety layer. They have no training "
            "seed, so their interval is Wilson's over rollouts."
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
                c = hcells.get((task, st, v))
                if c is None:
                    rows.append([task, st, v, 0, "-", "-", "-"])
                    continue
                rows.append(
                    [task, st, v, c["n"], _fmt_h(c), _fmt_per_seed(c), f"{c['reward']:.3f}"]
                )  # fmt: skip
            for b in ("oracle", "blind"):
                c = bracket_cells.get((task, st, b))
                if c is not None:
                    rew = f"{c['reward_mean']:.3f}"
                    rows.append([task, st, f"*{b} (scripted)*", c["n"], _fmt_cell(c), "-", rew])
    header = ["task", "visuals", "variant", "rollouts", "success % [hierarchical 95 %]",
              "per seed", "reward"]  # fmt: skip
    lines.append(_md_table(header, rows))
    lines.append("")
    if main_cells:
        plot_main(hcells, tasks, settings, variants, assets / "success.png", "success")
        plot_main(main_cells, tasks, settings, variants, assets / "reward.png", "reward")
        lines += [f"![success]({rel}/success.png)", "", f"![reward]({rel}/reward.png)", ""]

    lines += _pretraining_section(run, assets, summary)
    lines += _training_section(run, variants, summary)

    lines.append("## The paper's Table I beside it")
    lines.append("")
    lines.append(
        "Success % (the paper's real-robot trials) next to this run's success % in the *test* "
        "visual setting, per matching task, with the hierarchical 95 % interval. The paper's "
        "rewards use its own per-task scales; ours are in [0, 1] and are not comparable in "
        "magnitude. The paper's Frozen and MLP ablations are not in its Table I."
    )
    lines.append("")
    sim_cols = [t for t in tasks if t in SIM_TO_PAPER]
    header = ["row", *[f"paper {t}" for t in PAPER_TASKS]]
    header += [f"sim {t} ({SIM_TO_PAPER[t]}-like), test" for t in sim_cols]
    rows = []
    for v, label, paper_row in TABLE_ROWS:
        audioset = v in ("avid", "frozen_audio", "mlp_fusion")
        if audioset and not plan.get("avid_weights") and v not in variants:
            rows.append([label, *(["-"] * 3), *(["no AudioSet weights"] * len(sim_cols))])
            continue
        paper = PAPER_TABLE_I.get(paper_row) if paper_row else None
        row = [label]
        row += [f"{x:.1f}" for x in paper["success"]] if paper else ["-"] * 3
        for t in sim_cols:
            c = hcells.get((t, "test", v))
            row.append(_fmt_h(c) if c else "not run")
        rows.append(row)
    lines.append(_md_table(header, rows))
    lines.append("")
    lines.append(
        "Paper rewards (scooping / zipping): Ours 15.4 / 8.9, BYOL-A 2.3 / 3.8, "
        "Scratch 7.7 / 6.9, Vision-Only 2.5 / 4.4."
    )
    lines.append("")

    ref = plan["reference_variant"]
    lines += _contrast_sections(run, main, variants, ref, summary)
    lines += _control_section(run, main, ref, bracket_cells, hcells, summary)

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
                     _fmt_vs_main(rs, main_rs, val == base[key])]
                )  # fmt: skip
                plot_rows.append((fmt(val), c))
                summary["ablations"].setdefault(task, []).append(
                    {"ablation": key, "value": val, **_jsonable(c)}
                )
            if plot_rows:
                panels.append((f"{task}: {title}", plot_rows))
        plot_rows = []
        mlp = {"avid": "mlp_fusion", "avid_id": "mlp_id"}.get(ref, "mlp_fusion")
        for v, label in ((ref, "transformer"), (mlp, "MLP")):
            rs = [r for r in trs if r["variant"] == v and all(r[k] == base[k] for k in base)]
            if not rs:
                table_rows.append(["fusion", label, 0, "-", "-", "-"])
                continue
            c = cell(rs)
            table_rows.append(
                ["fusion", label, c["n"], _fmt_cell(c), f"{c['reward_mean']:.3f}",
                 _fmt_vs_main(rs, main_rs, v == ref)]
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
            "'vs main' is the row's success minus the main setting's on the same training and "
            "rollout seeds, in points, with the paired bootstrap's 95 % interval (seeds, then "
            "rollouts); * marks an interval that excludes zero (uncorrected: the ablations are "
            "descriptive). "
            + (
                f"Resolved at this number of rollouts: {', '.join(resolved)}."
                if resolved
                else "No difference is resolved at this number of rollouts."
            )
            + (
                " With one training seed the interval covers the rollouts' noise only, not the "
                "spread between training runs (the main table's 'per seed' column shows it)."
                if len(pre["ablation_seeds"]) == 1
                else ""
            )
        )
        lines.append("")
        lat_rs = [
            r
            for r in trs
            if r["variant"] == ref and r["data_pct"] == 100 and r["h"] == pre["main_h"]
        ]
        lines += _latency_section(run, task, lat_rs, ref)
    if grid:
        plot_ablations(grid, assets / "ablations.png")
        lines += [f"![ablations]({rel}/ablations.png)", ""]

    lines.append("## t-SNE of the fused embeddings")
    lines.append("")
    tsne_dir = run["out"] / "tsne"
    pngs = sorted(tsne_dir.glob("*.png")) if tsne_dir.is_dir() else []
    if pngs:
        lines.append(
            f"`ht policy tsne` on the `{ref}` model and on `scratch` (seed {pre['seeds'][0]}) of "
            f"each task (figures named task-variant), over expert episodes in both visual "
            f"settings ({pre['tsne_episodes_per_setting']} each, every {pre['tsne_stride']}th "
            "step): one colour per setting, light to dark over time. Pretrained vs scratch: "
            "the fused embedding of a policy whose audio encoder was pretrained against the "
            "frames, beside the same network whose audio encoder started from random weights."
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
        total = _elapsed(runs)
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
    "audio", "audio_donor", "success", "reward", "steps", "sim_time_s", "wall_s",
    "latency_p50_s", "rtt_wall_p50_ms", "rtt_wall_p95_ms", "executed",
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
