"""Interval maths for the report (numpy only).

Success is a Bernoulli outcome per rollout, but rollouts are not independent: they are nested in
training seeds, and the training seed usually dominates the variance (one seed of a variant
solves a task 5/7 times, the next 0/7). So the report's intervals come from a **two-level
(hierarchical) bootstrap**: resample the training seeds with replacement, then the rollouts
within each drawn seed; the statistic is the mean of the per-seed rates (every seed weighs the
same). Comparisons between variants are **paired**: both variants are rolled out on the same
rollout seeds (the same hidden geometry) for the same training seed, so the bootstrap resamples
(seed, rollout) pairs of outcome differences, not two independent samples. Its two-sided p value
is twice the smaller tail share of bootstrap differences at or beyond zero (with the +1 of
Davison and Hinkley, so it is never 0). Several contrasts are corrected for multiplicity with
Holm's step-down method (controls the family-wise error; no independence assumed).

The Wilson score interval over rollouts (which treats rollouts as independent) stays for the
scripted brackets, which have no training seed, and for reference.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = [
    "Z95",
    "hierarchical_rate",
    "holm",
    "mean_std",
    "paired_difference",
    "seed_spread",
    "wilson_interval",
]

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for k successes out of n trials: (low, high) in [0, 1]."""
    if isinstance(successes, bool) or not isinstance(successes, int | float):
        raise TypeError(f"successes must be an integer count, got {successes!r}")
    if isinstance(n, bool) or not isinstance(n, int | float):
        raise TypeError(f"n must be an integer count, got {n!r}")
    if int(successes) != successes or int(n) != n:
        raise ValueError(f"successes and n must be whole numbers, got {successes!r}, {n!r}")
    k, n = int(successes), int(n)
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"successes must be in 0..n ({n}), got {k}")
    if not z > 0:
        raise ValueError(f"z must be positive, got {z}")
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0.0 for a single value)."""
    vals = [float(v) for v in values]
    if not vals:
        raise ValueError("mean_std needs at least one value")
    m = sum(vals) / len(vals)
    if len(vals) == 1:
        return m, 0.0
    var = sum((v - m) ** 2 for v in vals) / (len(vals) - 1)
    return m, math.sqrt(var)


def seed_spread(per_seed: dict[int, Sequence[bool]]) -> dict[str, float | int]:
    """Per-seed success rates summarised over training seeds: mean, std (ddof 1), min, max."""
    if not per_seed:
        raise ValueError("seed_spread needs at least one seed")
    rates = []
    for seed, outcomes in sorted(per_seed.items()):
        if len(outcomes) == 0:
            raise ValueError(f"seed {seed} has no rollouts")
        rates.append(sum(bool(o) for o in outcomes) / len(outcomes))
    m, s = mean_std(rates)
    return {"seeds": len(rates), "mean": m, "std": s, "min": min(rates), "max": max(rates)}


BOOTSTRAP_REPS = 10_000


def _seed_means(per_seed: Sequence[np.ndarray], reps: int, rng: np.random.Generator) -> np.ndarray:
    """The two-level bootstrap of a mean of per-seed means: (reps,) statistics. Each of the
    `reps` draws picks len(per_seed) seeds with replacement and, independently for every pick,
    resamples that seed's values with replacement."""
    n_s = len(per_seed)
    pick = rng.integers(n_s, size=(reps, n_s))
    means = np.empty((reps, n_s))
    for i, vals in enumerate(per_seed):
        where = pick == i
        count = int(where.sum())
        if count == 0:
            continue
        rows = rng.integers(len(vals), size=(count, len(vals)))
        means[where] = vals[rows].mean(axis=1)
    return means.mean(axis=1)


def _check_groups(name: str, groups: Mapping[object, Sequence[float]]) -> list[np.ndarray]:
    if not groups:
        raise ValueError(f"{name} needs at least one training seed")
    out = []
    for seed, vals in sorted(groups.items(), key=lambda kv: str(kv[0])):
        arr = np.asarray([float(v) for v in vals], dtype=np.float64)
        if arr.size == 0:
            raise ValueError(f"{name}: seed {seed} has no rollouts")
        out.append(arr)
    return out


def hierarchical_rate(
    per_seed: Mapping[object, Sequence[bool]],
    *,
    reps: int = BOOTSTRAP_REPS,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, float | int]:
    """Success rate of one cell as the mean of its per-seed rates, with the percentile interval
    of the two-level bootstrap (seeds, then rollouts within seeds)."""
    groups = _check_groups("hierarchical_rate", per_seed)
    rng = np.random.default_rng(seed)
    stats = _seed_means(groups, reps, rng)
    a = (1.0 - level) / 2
    lo, hi = np.quantile(stats, [a, 1.0 - a])
    return {
        "rate": float(np.mean([g.mean() for g in groups])),
        "low": float(lo),
        "high": float(hi),
        "seeds": len(groups),
        "n": int(sum(g.size for g in groups)),
    }


def paired_difference(
    strata: Sequence[Mapping[object, Sequence[tuple[bool, bool]]]],
    *,
    reps: int = BOOTSTRAP_REPS,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, float | int]:
    """A - B success on paired rollouts, averaged over strata (tasks) that are resampled
    separately: each stratum maps a training seed to its (a_success, b_success) pairs, one per
    shared rollout seed. Returns the estimate (mean over strata of the mean over seeds of the
    per-seed mean difference), the bootstrap percentile interval and a two-sided p value."""
    if not strata:
        raise ValueError("paired_difference needs at least one stratum")
    rng = np.random.default_rng(seed)
    total = np.zeros(reps)
    est = 0.0
    n_pairs = n_seeds = 0
    for stratum in strata:
        diffs = {
            s: [float(bool(a)) - float(bool(b)) for a, b in pairs] for s, pairs in stratum.items()
        }
        groups = _check_groups("paired_difference", diffs)
        total += _seed_means(groups, reps, rng)
        est += float(np.mean([g.mean() for g in groups]))
        n_pairs += sum(g.size for g in groups)
        n_seeds += len(groups)
    total /= len(strata)
    est /= len(strata)
    a = (1.0 - level) / 2
    lo, hi = np.quantile(total, [a, 1.0 - a])
    below = (int(np.sum(total <= 0)) + 1) / (reps + 1)
    above = (int(np.sum(total >= 0)) + 1) / (reps + 1)
    return {
        "diff": est,
        "low": float(lo),
        "high": float(hi),
        "p": float(min(1.0, 2 * min(below, above))),
        "pairs": n_pairs,
        "seeds": n_seeds,
        "strata": len(strata),
    }


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p values, in the order given."""
    ps = [float(p) for p in p_values]
    if any(not 0.0 <= p <= 1.0 for p in ps):
        raise ValueError(f"p values must be in [0, 1], got {ps}")
    m = len(ps)
    order = sorted(range(m), key=lambda i: ps[i])
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * ps[i]))
        adjusted[i] = running
    return adjusted
