"""(c) of ``python -m ht_service.bench serve``: WebSocket sessions against a real server process,
each streaming 4 x 32 kHz audio and 30 Hz JPEG frames in real time with a chunk every h = 2
steps, per ``--keep-warm`` mode; beside them the floor, the chunk's encoders and head alone with
no server around them, paced the same way."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bench.serve_common import (
    BUDGET_MS,
    pct,
    run_robots,
    server_env,
    start_server,
    stop_server,
)
from ht_service.evidence.server import free_port
from ht_service.runtime import default_threads, default_workers

__all__ = ["bench_compute_floor", "bench_sessions", "part_c", "print_latency"]


def bench_compute_floor(
    bundle: Path, threads: int, ticks: int = 150, keep_warm: bool = False
) -> dict[str, Any]:
    """The chunk's own work with no server around it: one new frame through the vision encoder,
    one audio window through the audio encoder, the fusion head, paced as the ticks of (c) are
    (one every 66.7 ms, idle between). No network, queue or JPEG decode: a chunk in (c) cannot
    be faster than this on the same machine, so its p99 bounds what (c) can reach.
    ``keep_warm``: with the server's idle-priority spinners running (ht_service/server/warm.py).
    """
    from ht_service.runtime import BundlePolicy
    from ht_service.server.warm import KeepWarm

    warm = KeepWarm("always" if keep_warm else "off")
    warm.start()
    try:
        return _compute_floor(BundlePolicy(bundle, threads=threads, verify=False), ticks) | {
            "threads": threads,
            "keep_warm_threads": warm.running,
        }
    finally:
        warm.shutdown()


def _compute_floor(policy: Any, ticks: int) -> dict[str, Any]:
    policy.warm_up()
    rng = np.random.default_rng(0)
    crop = policy.manifest["image"]["crop"]
    shape = policy.manifest["graphs"]["audio"]["inputs"][0]["shape"]
    frame = (rng.random((1, 3, crop, crop)) * 255).astype(np.float32)
    spec = rng.standard_normal((1, 1, int(shape[2]), int(shape[3]))).astype(np.float32)
    cached = policy.embed_frames(np.repeat(frame, len(policy.frame_offsets), axis=0))
    parts: dict[str, list[float]] = {"vision": [], "audio": [], "head": [], "total": []}
    next_tick = time.perf_counter()
    for _ in range(ticks):
        next_tick += BUDGET_MS / 1e3
        t0 = time.perf_counter()
        new = policy.embed_frames(frame)
        t1 = time.perf_counter()
        audio = policy.embed_audio(spec)
        t2 = time.perf_counter()
        policy.head(np.concatenate([cached[:-1], new])[None], audio)
        t3 = time.perf_counter()
        for k, dt in (
            ("vision", t1 - t0),
            ("audio", t2 - t1),
            ("head", t3 - t2),
            ("total", t3 - t0),
        ):
            parts[k].append(dt * 1e3)
        time.sleep(max(0.0, next_tick - time.perf_counter()))
    out: dict[str, Any] = {"ticks": ticks}
    for k, xs in parts.items():
        out[k] = {"p50_ms": pct(xs, 50), "p99_ms": pct(xs, 99)}
    out["total_p99_fraction_of_budget"] = out["total"]["p99_ms"] / BUDGET_MS
    return out


def bench_sessions(
    bundle: Path,
    episode: Path,
    counts: list[int],
    duration_s: float,
    threads: int,
    workers: int,
    mode: str = "request",
    keep_warm: str = "sessions",
) -> dict[str, Any]:
    from ht_service.episodes import EpisodeReader

    port = free_port()
    proc = start_server(server_env(bundle, port, threads, workers, HT_KEEP_WARM=keep_warm), port)
    try:
        reader = EpisodeReader(episode)
        _ = reader.audio
        url = f"ws://127.0.0.1:{port}/v1/stream"
        results = {str(n): run_robots(url, reader, n, duration_s, mode) for n in counts}
        return {
            "budget_ms": BUDGET_MS,
            "server": {"ort_threads": threads, "infer_workers": workers, "keep_warm": keep_warm},
            "mode": mode,
            "duration_s": duration_s,
            "results": results,
        }
    finally:
        stop_server(proc)


def part_c(parser: Any, args: Any, bundle: Path, episode: Path) -> dict[str, Any]:
    """(c) for each ``--keep-warm`` mode: the floor, then the sessions, on the same machine."""
    counts = [int(x) for x in args.sessions.split(",") if x]
    server_threads = args.server_threads or default_threads()
    workers = args.workers or default_workers(server_threads)
    modes = [m.strip() for m in args.keep_warm.split(",") if m.strip()]
    from ht_service.server.warm import KEEP_WARM_MODES

    if not modes or any(m not in KEEP_WARM_MODES for m in modes):
        parser.error(f"--keep-warm takes modes among {KEEP_WARM_MODES}, got {args.keep_warm!r}")
    out: dict[str, Any] = {}
    for m in modes:  # each mode: the floor, then the sessions, on the same machine state
        out[m] = {
            "floor": bench_compute_floor(bundle, server_threads, keep_warm=m != "off"),
            "ws_sessions": bench_sessions(
                bundle, episode, counts, args.duration, server_threads, workers,
                args.mode, keep_warm=m,
            ),
        }  # fmt: skip
    return out


def print_latency(mode: str, floor: dict[str, Any], c: dict[str, Any]) -> None:
    def ms(k: str) -> str:
        return f"{floor[k]['p50_ms']:.1f} / {floor[k]['p99_ms']:.1f}"

    print(f"(c) HT_KEEP_WARM={mode}")
    print(
        f"(c) floor, the chunk's encoders and head alone ({floor['threads']} threads, paced at "
        f"15 Hz, {floor['keep_warm_threads']} keep-warm threads), p50 / p99 ms: vision "
        f"{ms('vision')}, audio {ms('audio')}, head {ms('head')}; all {ms('total')} "
        f"({floor['total_p99_fraction_of_budget']:.2f} of 66.7 ms at p99)"
    )
    print(f"(c) mode {c['mode']}, server {c['server']}, {c['duration_s']} s per count")
    for r in c["results"].values():
        print(
            f"(c) {r['sessions']} session(s) at 30 Hz, h=2: p50 {r['p50_ms']:.1f} ms "
            f"({r['p50_fraction_of_budget']:.2f} of 66.7 ms), p99 {r['p99_ms']:.1f} ms "
            f"({r['p99_fraction_of_budget']:.2f}); {r['chunks']}/{r['chunks_expected']} "
            f"chunks, {r['skipped_ticks']} skipped ticks, "
            f"errors {r['error_codes'] or 0}, {r['unanswered']} unanswered, "
            f"load {r['load_average_1min']:.1f}"
        )
        print(f"    server timings (median): {r['server_timings_median_ms']}")
