"""Timing shared by the benchmarks: alternatives run side by side in one process."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def time_interleaved(
    fns: dict[str, Callable[[], Any]], reps: int, warmup: int = 2
) -> dict[str, list[float]]:
    """Run the candidates alternately (A B A B ...), so a change in machine load (other jobs on a
    shared machine) hits them alike; returns milliseconds per call for each."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            out[k].append((time.perf_counter() - t) * 1e3)
    return out
