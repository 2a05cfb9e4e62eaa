"""(d) of ``python -m ht_service.bench serve --parts d``: capacity. First the model work of one
chunk period of 1, 2, ... robots in one process, unbatched and batched, alternating; then one
real server per setting (precision x batching x frame skipping), all up at once and measured in
turn at every robot count: latency, throughput, the server's encoder counters, and the most
robots each setting served."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bench.serve_common import (
    BUDGET_MS,
    int8_bundle,
    ratios,
    run_robots,
    scrape_metrics,
    server_env,
    start_server,
    stop_server,
    summarize,
)
from ht_service.bench.timing import time_interleaved
from ht_service.evidence.server import free_port
from ht_service.runtime import default_threads, default_workers

__all__ = [
    "bench_batch_compute", "bench_capacity", "encoder_counts", "part_d", "print_capacity",
    "served",
]  # fmt: skip


def encoder_counts(before: dict[str, float], after: dict[str, float]) -> dict[str, Any]:
    """What the server's encoders did between two scrapes (ht_service/server/metrics.py)."""

    def d(key: str) -> float:
        return after.get(key, 0.0) - before.get(key, 0.0)

    out: dict[str, Any] = {}
    for enc in ("vision", "audio"):
        calls = d(f'ht_encoder_calls_total{{encoder="{enc}"}}')
        rows = d(f'ht_encoder_rows_total{{encoder="{enc}"}}')
        out[enc] = {
            "calls": int(calls),
            "rows": int(rows),
            "batched_calls": int(d(f'ht_encoder_batched_calls_total{{encoder="{enc}"}}')),
            "rows_per_call": rows / calls if calls else 0.0,
        }
    received = d('ht_ws_messages_total{type="frame"}')
    skipped = d("ht_frames_skipped_total")
    out["frames_received"] = int(received)
    out["frames_encoded"] = int(d("ht_frames_encoded_total"))
    out["frames_skipped"] = int(skipped)
    out["encoder_passes_saved_fraction"] = skipped / received if received else 0.0
    return out


def served(r: dict[str, Any]) -> bool:
    """Robots served: p99 within the budget and at least 95 % of the chunks answered."""
    return r["p99_ms"] <= BUDGET_MS and r["chunks"] >= 0.95 * max(1, r["chunks_expected"])


def bench_batch_compute(
    bundle: Path, episode: Path, counts: list[int], threads: int, reps: int
) -> dict[str, Any]:
    """The model work of one chunk period of ``n`` robots (each: two new camera frames
    decoded and encoded, one chunk), as the server runs it without batching (each frame and
    chunk on its own, ``StreamSession.encode_pending`` / ``compute``) and with it (the frames
    of all robots in one job, their chunks in one job: ht_service/server/batching.py); the two
    alternate, in one process, with no network or queueing: the throughput batching adds."""
    from ht_service.episodes import EpisodeReader
    from ht_service.imaging import ImageLimits
    from ht_service.runtime import BundlePolicy
    from ht_service.server.batching import _chunk_batch, _frames_batch
    from ht_service.server.session import Hello, StreamSession

    policy = BundlePolicy(bundle, threads=threads, verify=False)
    policy.warm_up()
    r = EpisodeReader(episode)
    rate = int(r.meta["audio_rate_hz"])
    audio = np.ascontiguousarray(r.audio[: 3 * rate])
    jpegs = [r.jpeg(i) for i in range(r.n_frames)]
    hello = Hello(int(audio.shape[1]), rate, str(audio.dtype), 30.0, "request", 2, None, None)

    def robots(n: int) -> list[Any]:
        out = []
        for k in range(n):
            s = StreamSession(policy, hello, ImageLimits(), frame_skip=False)
            for row in range(0, len(audio), rate // 2):
                s.push_audio(audio[row : row + rate // 2], row, row / rate)
            for i in range(60):
                s.add_frame(jpegs[(i + k) % len(jpegs)], i / 30)
            s.encode_pending()
            out.append(s)
        return out

    def cycle(group: list[Any], batched: bool) -> Any:
        """One chunk period of ``group``: two new frames each, then a chunk each."""
        step = [60]

        def run() -> None:
            for k, s in enumerate(group):
                for j in range(2):
                    s.add_frame(jpegs[(step[0] + j + k) % len(jpegs)], (step[0] + j) / 30)
            t = (step[0] + 1) / 30
            step[0] += 2
            if not batched:
                for s in group:
                    s.encode_pending(1)
                    s.encode_pending(1)
                    s.compute(t)
                return
            for _ in range(2):
                _frames_batch(None, 8, [(s, 1) for s in group])
            out = _chunk_batch(None, 8, [(s, t) for s in group])
            bad = [x for x in out if isinstance(x, BaseException)]
            if bad:
                raise bad[0]

        return run

    results: dict[str, Any] = {}
    for n in counts:
        times = time_interleaved(
            {"unbatched": cycle(robots(n), False), "batched": cycle(robots(n), True)},
            reps,
            warmup=1,
        )
        results[str(n)] = {
            "robots": n,
            "unbatched": summarize(times["unbatched"]),
            "batched": summarize(times["batched"]),
            **ratios("throughput_gain", times["unbatched"], times["batched"]),
        }
    return {"threads": threads, "work": "per robot: 2 frames (JPEG decode + vision) + 1 chunk",
            "results": results}  # fmt: skip


def bench_capacity(
    bundles: dict[str, Path],
    episode: Path,
    counts: list[int],
    duration_s: float,
    threads: int,
    workers: int,
    batching: list[str],
    frame_skip: list[str],
    mode: str = "request",
    h: int = 2,
    batch_wait_ms: float | None = None,
    batch_max: int | None = None,
) -> dict[str, Any]:
    """(d): one server per setting (precision x batching x frame skipping), all up at once;
    for each robot count every setting is measured in turn (the order rotating), so they see
    the same machine. Returns per setting and count the latency, throughput and encoder counts,
    and the most robots each setting served (:func:`served`)."""
    from ht_service.episodes import EpisodeReader

    configs = [(prec, b, fs) for prec in bundles for b in batching for fs in frame_skip]
    names = {
        c: f"{c[0]}, batching {c[1]}" + (f", frame skip {c[2]}" if len(frame_skip) > 1 else "")
        for c in configs
    }
    servers: dict[tuple, tuple[subprocess.Popen, int]] = {}
    try:
        for c in configs:
            port = free_port()
            extra = {
                "HT_BATCH": "1" if c[1] == "on" else "0",
                "HT_FRAME_SKIP": "1" if c[2] == "on" else "0",
            }
            if batch_wait_ms is not None:
                extra["HT_BATCH_WAIT_MS"] = str(batch_wait_ms)
            if batch_max is not None:
                extra["HT_BATCH_MAX"] = str(batch_max)
            servers[c] = (
                start_server(server_env(bundles[c[0]], port, threads, workers, **extra), port),
                port,
            )
        reader = EpisodeReader(episode)
        _ = reader.audio
        results: dict[str, dict[str, Any]] = {names[c]: {} for c in configs}
        for i, n in enumerate(counts):
            k = i % len(configs)
            for c in configs[k:] + configs[:k]:
                port = servers[c][1]
                before = scrape_metrics(port)
                r = run_robots(f"ws://127.0.0.1:{port}/v1/stream", reader, n, duration_s, mode, h)
                r["encoders"] = encoder_counts(before, scrape_metrics(port))
                r["throughput_chunks_per_s"] = r["chunks"] / duration_s
                r["served"] = served(r)
                results[names[c]][str(n)] = r
    finally:
        for proc, _ in servers.values():
            stop_server(proc)
    capacity = {
        name: max([int(n) for n, r in res.items() if r["served"]], default=0)
        for name, res in results.items()
    }
    ratios: dict[str, Any] = {}
    if "off" in batching and "on" in batching:
        for prec in bundles:
            for fs in frame_skip:
                off, on = results[names[(prec, "off", fs)]], results[names[(prec, "on", fs)]]
                ratios[names[(prec, "on", fs)]] = {
                    n: {
                        "throughput_on_over_off": on[n]["throughput_chunks_per_s"]
                        / max(off[n]["throughput_chunks_per_s"], 1e-9),
                        "p99_on_over_off": on[n]["p99_ms"] / off[n]["p99_ms"],
                    }
                    for n in on
                }
    return {
        "budget_ms": BUDGET_MS,
        "server": {"ort_threads": threads, "infer_workers": workers, "mode": mode, "h": h},
        "duration_s": duration_s,
        "served_means": "p99 <= the budget and >= 95 % of the chunks answered",
        "capacity_robots": capacity,
        "batching_ratios": ratios,
        "results": results,
    }


def _choices(parser: Any, flag: str, raw: str, allowed: tuple[str, ...]) -> list[str]:
    got = [x.strip() for x in raw.split(",") if x.strip()]
    if not got or any(x not in allowed for x in got) or len(set(got)) != len(got):
        parser.error(f"{flag} takes distinct values among {', '.join(allowed)}, got {raw!r}")
    return got


def part_d(parser: Any, args: Any, cache: Path, bundle: Path, episode: Path) -> dict[str, Any]:
    precisions = _choices(parser, "--precision", args.precision, ("float", "int8"))
    batching = _choices(parser, "--batching", args.batching, ("off", "on"))
    frame_skip = _choices(parser, "--frame-skip", args.frame_skip, ("off", "on"))
    try:
        robots = [int(x) for x in args.robots.split(",") if x.strip()]
    except ValueError:
        parser.error(f"--robots takes robot counts like 1,2,4, got {args.robots!r}")
    if not robots or min(robots) < 1:
        parser.error(f"--robots takes robot counts of at least 1, got {args.robots!r}")
    if not 1 <= args.h <= 8:
        parser.error(f"--h must be in 1..8 (the horizon), got {args.h}")
    bundles = {"float": bundle}
    if "int8" in precisions:
        bundles["int8"] = int8_bundle(cache, bundle, args.model)
    bundles = {k: bundles[k] for k in precisions}
    threads = args.server_threads or default_threads()
    out = {
        "compute": {
            prec: bench_batch_compute(b, episode, robots, threads, args.reps)
            for prec, b in bundles.items()
        }
    }
    out.update(
        bench_capacity(
            bundles, episode, robots, args.duration, threads,
            args.workers or default_workers(threads), batching, frame_skip, args.mode, args.h,
            args.batch_wait_ms, args.batch_max,
        )
    )  # fmt: skip
    return out


def print_capacity(d: dict[str, Any]) -> None:
    for prec, comp in d["compute"].items():
        for r in comp["results"].values():
            print(
                f"(d) {prec} model work of {r['robots']} robot(s) per chunk period "
                f"({comp['work']}), median (min): unbatched {r['unbatched']['median_ms']:.1f} "
                f"({r['unbatched']['min_ms']:.1f}) ms, batched {r['batched']['median_ms']:.1f} "
                f"({r['batched']['min_ms']:.1f}) ms -> {r['throughput_gain_median']:.2f}x "
                f"({r['throughput_gain_min']:.2f}x) throughput"
            )
    print(
        f"(d) capacity, server {d['server']}, {d['duration_s']} s per setting and count; served ="
        f" {d['served_means']}"
    )
    for name, res in d["results"].items():
        print(f"(d) {name}: {d['capacity_robots'][name]} robot(s) served")
        for r in res.values():
            e = r["encoders"]
            print(
                f"    {r['sessions']} robot(s): p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms "
                f"({r['p99_fraction_of_budget']:.2f} of the budget), "
                f"{r['chunks']}/{r['chunks_expected']} chunks "
                f"({r['throughput_chunks_per_s']:.1f}/s), errors {r['error_codes'] or 0}; "
                f"vision {e['vision']['calls']} calls "
                f"{e['vision']['rows_per_call']:.2f} rows/call, audio {e['audio']['calls']} calls "
                f"{e['audio']['rows_per_call']:.2f} rows/call; frames never encoded "
                f"{e['encoder_passes_saved_fraction']:.0%}; load {r['load_average_1min']:.1f}"
            )
    for name, per_n in d["batching_ratios"].items():
        shown = ", ".join(
            f"{n}: {v['throughput_on_over_off']:.2f}x throughput, p99 x{v['p99_on_over_off']:.2f}"
            for n, v in per_n.items()
        )
        print(f"(d) {name} against batching off: {shown}")
