"""Interval maths for the report (numpy only).

Success is a Bernoulli outcome per rollout, so the report gives a 95 % Wilson score interval over
the rollouts (it behaves at 0 % and 100 % and for small n, where the normal approximation gives
nonsense), and, separately, the spread of the per-seed success rates over training seeds (how
much the result depends on the training run).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["Z95", "mean_std", "seed_spread", "wilson_interval"]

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
