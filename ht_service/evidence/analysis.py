"""The statistics of an evidence run, from its recorded rollouts (numpy only; no plotting, no
markdown: report.py prints what this computes).

- **Cells** (task x visual setting x variant): the mean of the per-seed success rates with the
  two-level bootstrap interval (training seeds, then rollouts; `stats.hierarchical_rate`), the
  per-seed counts, and the Wilson interval over rollouts for reference.
- **The primary contrast**, fixed in the preset before the run (`Preset.primary`, by default
  in-domain AVID vs vision-only on test visuals): the paired difference on shared rollout
  seeds, pooled over the run's tasks (each task resampled separately; the estimate is the mean
  of the task differences), at the 95 % level with no correction: it is the one test the run
  was planned for.
- **Secondary contrasts** (every other audio variant vs vision-only, and "Ours" vs scratch and
  vs BYOL-A, per task and setting; plus the primary per task): the same paired bootstrap, their
  p values adjusted together with Holm's method; a contrast is *resolved* when its adjusted p
  is below 0.05.
- **Audio controls** (`presets.CONTROLS`): the reference variant with its real audio minus the
  same variant with shuffled / contact-free audio, on the same training and rollout seeds,
  Holm-adjusted as one family.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from typing import Any

from ht_service.evidence.stats import (
    BOOTSTRAP_REPS,
    hierarchical_rate,
    holm,
    paired_difference,
    wilson_interval,
)

__all__ = [
    "cell_stats",
    "control_contrasts",
    "outcomes",
    "pairs",
    "primary_contrast",
    "secondary_contrasts",
]

ALPHA = 0.05


def outcomes(records: Iterable[dict[str, Any]]) -> dict[int, dict[int, bool]]:
    """training seed -> rollout seed -> success (a later record of the same key wins)."""
    out: dict[int, dict[int, bool]] = defaultdict(dict)
    for r in records:
        out[int(r["seed"])][int(r["rollout_seed"])] = bool(r["success"])
    return dict(out)


def pairs(
    a: dict[int, dict[int, bool]], b: dict[int, dict[int, bool]]
) -> dict[int, list[tuple[bool, bool]]]:
    """(a, b) outcome pairs on the (training seed, rollout seed) keys both have."""
    out: dict[int, list[tuple[bool, bool]]] = {}
    for s in sorted(set(a) & set(b)):
        shared = sorted(set(a[s]) & set(b[s]))
        if shared:
            out[s] = [(a[s][k], b[s][k]) for k in shared]
    return out


def cell_stats(records: Sequence[dict[str, Any]], reps: int = BOOTSTRAP_REPS) -> dict[str, Any]:
    """One cell: per-seed counts, the seed-mean rate with its hierarchical 95 % interval, the
    Wilson interval over rollouts, and the reward (mean of per-seed means)."""
    if not records:
        raise ValueError("cell_stats needs at least one rollout record")
    by_seed: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        by_seed[int(r["seed"])].append(r)
    h = hierarchical_rate(
        {s: [bool(r["success"]) for r in rs] for s, rs in by_seed.items()}, reps=reps
    )
    n = len(records)
    k = sum(bool(r["success"]) for r in records)
    seed_rewards = [sum(float(r["reward"]) for r in rs) / len(rs) for rs in by_seed.values()]
    return {
        "n": n,
        "successes": k,
        "rate": h["rate"],
        "ci95": (h["low"], h["high"]),
        "wilson95": wilson_interval(k, n),
        "seeds": len(by_seed),
        "per_seed": {
            s: (sum(bool(r["success"]) for r in rs), len(rs)) for s, rs in sorted(by_seed.items())
        },
        "reward": sum(seed_rewards) / len(seed_rewards),
    }


def _by_cell(records: Iterable[dict[str, Any]]) -> dict[tuple[str, str, str], list[dict]]:
    out: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for r in records:
        out[(r["task"], r["setting"], r["variant"])].append(r)
    return out


def _contrast(
    strata: list[dict[int, list[tuple[bool, bool]]]], reps: int, seed: int
) -> dict[str, Any] | None:
    strata = [s for s in strata if s]
    if not strata:
        return None
    return paired_difference(strata, reps=reps, seed=seed)


def primary_contrast(
    main: Sequence[dict[str, Any]],
    primary: Sequence[str],
    tasks: Sequence[str],
    reps: int = BOOTSTRAP_REPS,
) -> dict[str, Any] | None:
    """The preset's primary contrast (variant, versus, setting), paired and pooled over
    `tasks` (only tasks where both variants were rolled out count)."""
    a, b, setting = primary
    cells = _by_cell(main)
    strata, used = [], []
    for t in tasks:
        ra, rb = cells.get((t, setting, a)), cells.get((t, setting, b))
        if ra and rb:
            p = pairs(outcomes(ra), outcomes(rb))
            if p:
                strata.append(p)
                used.append(t)
    res = _contrast(strata, reps, seed=1)
    if res is None:
        return None
    return {"variant": a, "versus": b, "setting": setting, "tasks": used, **res}


def _family(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    adj = holm([r["p"] for r in rows]) if rows else []
    for r, p in zip(rows, adj, strict=True):
        r["p_holm"] = p
        r["resolved"] = p < ALPHA
    return rows


def secondary_contrasts(
    main: Sequence[dict[str, Any]],
    variants: Sequence[str],
    reference: str,
    reps: int = BOOTSTRAP_REPS,
) -> list[dict[str, Any]]:
    """Per task and setting: every audio variant vs vision-only, and the reference ("Ours") vs
    scratch and vs BYOL-A; one Holm family."""
    cells = _by_cell(main)
    wanted: list[tuple[str, str]] = [(v, "vision_only") for v in variants if v != "vision_only"]
    wanted += [(reference, v) for v in ("scratch", "byola") if v in variants and v != reference]
    rows = []
    for t, st in sorted({(t, st) for t, st, _ in cells}):
        for a, b in wanted:
            ra, rb = cells.get((t, st, a)), cells.get((t, st, b))
            if not ra or not rb:
                continue
            res = _contrast([pairs(outcomes(ra), outcomes(rb))], reps, seed=2)
            if res is not None:
                rows.append({"task": t, "setting": st, "variant": a, "versus": b, **res})
    return _family(rows)


def control_contrasts(
    rollouts: Sequence[dict[str, Any]],
    main: Sequence[dict[str, Any]],
    reference: str,
    reps: int = BOOTSTRAP_REPS,
) -> list[dict[str, Any]]:
    """Per task, setting and audio control: the reference variant's success with real audio
    minus with the control's audio, on the control rollouts' seeds; one Holm family. Each row
    also holds both cells."""
    real = _by_cell(r for r in main if r["variant"] == reference)
    ctrl: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for r in rollouts:
        if r.get("audio", "real") != "real" and r["variant"] == reference:
            ctrl[(r["task"], r["setting"], r["audio"])].append(r)
    rows = []
    for (t, st, c), rs in sorted(ctrl.items()):
        base = real.get((t, st, reference))
        if not base:
            continue
        res = _contrast([pairs(outcomes(base), outcomes(rs))], reps, seed=3)
        if res is None:
            continue
        keys = {(int(r["seed"]), int(r["rollout_seed"])) for r in rs}
        base_same = [r for r in base if (int(r["seed"]), int(r["rollout_seed"])) in keys]
        rows.append(
            {
                "task": t,
                "setting": st,
                "control": c,
                "real": cell_stats(base_same, reps),
                "controlled": cell_stats(rs, reps),
                "keys": sorted(keys),
                **res,
            }
        )
    return _family(rows)
