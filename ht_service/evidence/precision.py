"""Closed-loop effect of a bundle's precision: the same rollouts (``ht sim eval``'s episode, the
evidence run's :func:`ht_service.evidence.rollout.rollout`) on a float32 bundle and on its int8
(or fp16) copy, each served by a real server (``ServedBundle``), with the same rollout seeds, so
the two success rates are a paired comparison.

    ht evidence precision --bundle B --quantized Q --task spatula --rollouts 10 --out DIR

One JSON line per rollout in ``DIR/precision.jsonl`` (appended and flushed one by one, keyed by
bundle id and rollout seed: a rerun continues where it stopped), and ``DIR/precision.json``
with both success rates, their 95 % Wilson intervals and the paired counts (seeds where only
one of the two succeeded).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ht_service.evidence.pipeline import append_jsonl, read_jsonl
from ht_service.evidence.stats import wilson_interval

__all__ = ["PRECISION_JSONL", "compare_precision", "summarize"]

PRECISION_JSONL = "precision.jsonl"
SUMMARY_JSON = "precision.json"


def _label(bundle: Path) -> str:
    from ht_service.bundle import bundle_precision, load_manifest

    return bundle_precision(load_manifest(bundle))


def summarize(records: Sequence[dict[str, Any]], labels: Sequence[str]) -> dict[str, Any]:
    """Success rate per label (with its Wilson interval) and the paired counts per seed."""
    by: dict[str, dict[int, bool]] = {k: {} for k in labels}
    rewards: dict[str, list[float]] = {k: [] for k in labels}
    for r in records:
        if r.get("label") in by:
            by[r["label"]][int(r["rollout_seed"])] = bool(r["success"])
            rewards[r["label"]].append(float(r["reward"]))
    out: dict[str, Any] = {"labels": list(labels), "rates": {}}
    for k in labels:
        n, s = len(by[k]), sum(by[k].values())
        out["rates"][k] = {
            "rollouts": n,
            "successes": s,
            "success_rate": s / n if n else None,
            "ci95": list(wilson_interval(s, n)) if n else None,
            "mean_reward": sum(rewards[k]) / len(rewards[k]) if rewards[k] else None,
        }
    if len(labels) == 2:
        a, b = labels
        common = sorted(set(by[a]) & set(by[b]))
        out["paired"] = {
            "seeds": len(common),
            "both": sum(by[a][s] and by[b][s] for s in common),
            f"only_{a}": sum(by[a][s] and not by[b][s] for s in common),
            f"only_{b}": sum(by[b][s] and not by[a][s] for s in common),
            "neither": sum(not by[a][s] and not by[b][s] for s in common),
        }
        ra, rb = out["rates"][a]["success_rate"], out["rates"][b]["success_rate"]
        out["success_change"] = None if ra is None or rb is None else rb - ra
    return out


def compare_precision(
    bundle: str | Path,
    quantized: str | Path,
    out: str | Path,
    *,
    task: str = "spatula",
    rollouts: int = 10,
    first_seed: int = 10_000,
    setting: str = "train",
    h: int = 2,
    duration_s: float | None = None,
    render: tuple[int, int] = (96, 128),
    threads: int = 1,
    log: Any = None,
) -> dict[str, Any]:
    """Run ``rollouts`` episodes (seeds ``first_seed`` ...) on both bundles; returns (and
    writes to ``out/precision.json``) the summary of :func:`summarize`."""
    from ht_service.bundle import bundle_id
    from ht_service.evidence.rollout import rollout
    from ht_service.evidence.server import ServedBundle

    if rollouts < 1:
        raise ValueError(f"rollouts must be >= 1, got {rollouts}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pairs = [(Path(bundle), _label(Path(bundle))), (Path(quantized), _label(Path(quantized)))]
    if pairs[0][1] != "float32":
        raise ValueError(f"--bundle must be a float32 bundle, {pairs[0][0]} is {pairs[0][1]}")
    if pairs[1][1] == "float32":
        raise ValueError(f"--quantized {pairs[1][0]} is float32 (make one: ht bundle quantize)")
    seeds = [first_seed + i for i in range(rollouts)]
    path = out / PRECISION_JSONL
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    from client.sim.tasks import make_task

    sim = make_task(task, render_size=tuple(render))
    try:
        for b, label in pairs:
            bid = bundle_id(b)
            done = {
                int(r["rollout_seed"])
                for r in read_jsonl(path)
                if r.get("bundle_id") == bid and r.get("task") == task
                and r.get("setting") == setting and r.get("h") == h
            }  # fmt: skip
            todo = [s for s in seeds if s not in done]
            if not todo:
                continue
            logs = out / "logs" / f"serve-{label}.log"
            with ServedBundle(b, log_path=logs, threads=threads) as srv:
                for seed in todo:
                    r = rollout(sim, seed, setting, srv.url, h=h, duration_s=duration_s)
                    m = r.get("metrics", {})
                    rec = {
                        "label": label, "bundle": str(b), "bundle_id": bid, "task": task,
                        "setting": setting, "h": h, "rollout_seed": seed,
                        "success": bool(r["success"]), "reward": float(r["reward"]),
                        "steps": r.get("steps"), "latency_p50_s": m.get("latency_p50_s"),
                        "wall_s": r.get("rollout_wall_s"), "time": time.time(),
                    }  # fmt: skip
                    append_jsonl(path, rec)
                    if log is not None:
                        log(f"[precision] {label} seed {seed}: success {rec['success']}")
    finally:
        sim.close()
    ids = {bundle_id(b) for b, _ in pairs}
    records = [
        r for r in read_jsonl(path)
        if r.get("bundle_id") in ids and r.get("task") == task and r.get("setting") == setting
        and r.get("h") == h and int(r.get("rollout_seed", -1)) in set(seeds)
    ]  # fmt: skip
    summary = summarize(records, [label for _, label in pairs])
    summary.update(
        {"task": task, "setting": setting, "h": h, "seeds": seeds, "render": list(render),
         "bundles": {label: str(b) for b, label in pairs}, "duration_s": duration_s}
    )  # fmt: skip
    (out / SUMMARY_JSON).write_text(json.dumps(summary, indent=2) + "\n")
    return summary
