"""``python -m ht_service.bench serve [--json]``: serving benchmarks on the full-size model.

(a) ONNX Runtime vs torch eager, same inputs, same thread count (one full forward, batch 1);
(b) a streaming tick with the frame-embedding cache vs an uncached full forward (both from JPEG
    frames and raw capture audio, as the server receives them);
(c) WebSocket sessions against a real server process, each streaming 4 x 32 kHz audio and 30 Hz
    JPEG frames in real time and getting a chunk every h = 2 control steps (``--mode request``:
    the client sends ``act``; ``--mode tick``: the server ticks): latency from the message that
    completes the observation to the chunk received, p50/p99, as a fraction of the 66.7 ms
    budget; beside it the floor: the chunk's encoders and head alone, paced the same way;
(d) capacity: the same robots against one server per setting (cross-session batching off / on,
    float / int8 bundle, frame skipping), all started at once and measured in turn for each robot
    count, so every setting sees the same machine: the most robots served (p99 within the
    budget, at least 95 % of the chunks answered), throughput, and the server's encoder counters
    (passes, rows, batched calls, frames never encoded).

The model is ``ModelConfig.paper()`` with random weights (speed does not depend on the values),
exported once to a cache folder. Not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bench.timing import time_interleaved
from ht_service.runtime import default_threads, default_workers

BUDGET_MS = 2 / 30.0 * 1e3  # h = 2 steps at 30 Hz


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def _summ(xs: list[float]) -> dict[str, float]:
    return {"median_ms": _pct(xs, 50), "min_ms": min(xs), "p90_ms": _pct(xs, 90), "n": len(xs)}


def _ratios(key: str, slow: list[float], fast: list[float]) -> dict[str, float]:
    """How many times faster ``fast`` ran than ``slow``: median over median, best over best."""
    return {f"{key}_median": _pct(slow, 50) / _pct(fast, 50), f"{key}_min": min(slow) / min(fast)}


def build_paper_bundle(
    cache: Path, episodes: list[Path], model: str = "paper"
) -> tuple[Any, Any, Any, Path]:
    """ModelConfig.paper() (or ``tiny``, for a smoke test) with random weights, exported once
    (reused from ``cache`` if present)."""
    import torch

    from ht_service.export import export_bundle
    from ht_service.frontend import FrontendConfig
    from ht_service.policy import ModelConfig, Normalization, PolicyNet

    torch.manual_seed(0)
    cfg = ModelConfig.named(model)
    net = PolicyNet(cfg).eval()
    out = cache / f"{model}_bundle"
    rng = np.random.default_rng(0)
    fc = FrontendConfig.preset(cfg.audio_preset)
    mean, std = rng.normal(-30, 5, fc.n_bins), rng.uniform(5, 15, fc.n_bins)
    fc = fc.with_normalization(mean, std)
    norm = Normalization(
        action_mean=np.zeros(6),
        action_std=np.full(6, 0.01),
        audio_mean=mean,
        audio_std=std,
        frontend=fc.to_dict(),
    )
    if not (out / "manifest.json").is_file():
        export_bundle(
            net, cfg, norm, out, check_episodes=episodes[:1], n_check=2, overwrite=True,
            training={"bench": "random weights"},
        )  # fmt: skip
    return net, cfg, norm, out


def bench_ort_vs_torch(net: Any, bundle: Path, threads: int, reps: int) -> dict[str, Any]:
    import torch

    from ht_service.runtime import BundlePolicy

    torch.set_num_threads(threads)
    policy = BundlePolicy(bundle, threads=threads)
    rng = np.random.default_rng(1)
    s = policy.manifest["image"]["crop"]
    shape = policy.manifest["graphs"]["audio"]["inputs"][0]["shape"]
    images = rng.uniform(0, 255, (1, 4, 3, s, s)).astype(np.float32)
    spec = rng.normal(0, 1, (1, 1, int(shape[2]), int(shape[3]))).astype(np.float32)
    ti, ts = torch.from_numpy(images), torch.from_numpy(spec)

    def run_torch() -> None:
        with torch.inference_mode():
            net(ti, ts)

    def run_ort() -> None:
        fe = policy.embed_frames(images[0])
        ae = policy.embed_audio(spec)
        policy.head_normalized(fe[None], ae)

    with torch.inference_mode():
        times = time_interleaved({"torch": run_torch, "ort": run_ort}, reps)
    t_torch, t_ort = times["torch"], times["ort"]
    with torch.inference_mode():
        ref = net(ti, ts).numpy()
    fe = policy.embed_frames(images[0])
    got = policy.head_normalized(fe[None], policy.embed_audio(spec))
    return {
        "threads": threads,
        "torch_eager": _summ(t_torch),
        "onnxruntime": _summ(t_ort),
        **_ratios("speedup", t_torch, t_ort),
        "max_abs_diff": float(np.max(np.abs(got - ref))),
    }


def bench_cached_tick(bundle: Path, episode: Path, threads: int, reps: int) -> dict[str, Any]:
    from ht_service.episodes import EpisodeReader
    from ht_service.imaging import decode_jpeg
    from ht_service.runtime import BundlePolicy, select_frame_indices
    from ht_service.server.session import Hello, StreamSession

    policy = BundlePolicy(bundle, threads=threads)
    r = EpisodeReader(episode)
    t_obs = float(r.frame_times_s[-1])
    end = r.sample_at_time(t_obs)
    idx = select_frame_indices(r.frame_times_s, t_obs, policy.frame_offsets, 30.0)
    jpegs = [r.jpeg(i) for i in idx]
    audio = np.ascontiguousarray(r.audio[:end])

    def uncached() -> None:
        policy.act([decode_jpeg(j) for j in jpegs], audio, 32000)

    hello = Hello(4, 32000, r.meta["audio_dtype"], 30.0, "request", 2, None, None)
    session = StreamSession(policy, hello, 4096 * 4096)
    first = r.first_sample_counter
    t_a = float(r.audio_capture_time_s[0])
    for row in range(0, end, 16000):
        session.push_audio(audio[row : row + 16000], first + row, t_a + row / 32000)
    for i in sorted(set(idx)):
        session.add_frame(r.jpeg(i), float(r.frame_times_s[i]))
    session.encode_pending()
    block = 32000 // 30
    t_next = [t_obs]

    def cached() -> None:
        # a new audio block arrives (one control step), then the tick: spectrogram window +
        # audio encoder + head; the 4 frame embeddings come from the cache
        row = int(np.random.default_rng(len(t_next)).integers(0, end - block))
        t_next[0] += block / 32000
        session.push_audio(
            np.ascontiguousarray(r.audio[row : row + block]), int(session.next_sample), t_next[0]
        )
        session.compute(t_obs)

    times = time_interleaved({"uncached": uncached, "cached": cached}, reps)
    t_unc, t_cac = times["uncached"], times["cached"]
    res = session.compute(t_obs)
    return {
        "threads": threads,
        "uncached_forward": _summ(t_unc),
        "cached_tick": _summ(t_cac),
        **_ratios("ratio", t_unc, t_cac),
        "tick_frames_cached": res.timings["frames_cached"],
        "tick_breakdown_ms": {k: round(v, 3) for k, v in res.timings.items() if k.endswith("_ms")},
    }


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
        out[k] = {"p50_ms": _pct(xs, 50), "p99_ms": _pct(xs, 99)}
    out["total_p99_fraction_of_budget"] = out["total"]["p99_ms"] / BUDGET_MS
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _session(
    url: str, reader: Any, duration_s: float, lat: list[float], info: dict, mode: str, h: int = 2
) -> None:
    """One robot: frames and audio at 30 Hz in real time; a chunk every ``h`` control steps,
    either asked for (``mode="request"``: an ``act`` after every ``h``-th step) or the server's
    own ticks (``mode="tick"``). Latency: the message that completed the observation (the ``act``,
    or the audio block whose end crossed the tick time) sent -> the chunk received."""
    import bisect

    import websockets

    from ht_service import wire

    rate = int(reader.meta["audio_rate_hz"])
    block = rate // 30  # one control step of audio
    audio = reader.audio
    n_rows = audio.shape[0]
    async with websockets.connect(url, max_size=None) as ws:
        await ws.send(
            wire.pack(
                {"type": "hello", "protocol": 1, "audio_channels": int(audio.shape[1]),
                 "audio_rate_hz": rate, "audio_dtype": str(audio.dtype), "camera_rate_hz": 30.0,
                 "mode": mode, "h": h}
            )
        )  # fmt: skip
        welcome = wire.unpack(await ws.recv())
        assert welcome["type"] == "welcome", welcome
        pending: dict[int, float] = {}
        block_ends: list[float] = []  # tick mode: capture time at the end of each block sent
        block_sent: list[float] = []

        async def reader_task() -> None:
            while True:
                msg = wire.unpack(await ws.recv())
                if msg["type"] == "chunk":
                    if mode == "tick":
                        k = bisect.bisect_left(block_ends, msg["observation_time"] - 1e-9)
                        t0 = block_sent[k] if k < len(block_sent) else None
                    else:
                        t0 = pending.pop(msg["request_id"], None)
                    if t0 is not None:
                        lat.append((time.perf_counter() - t0) * 1e3)
                        info.setdefault("timings", []).append(msg["timings"])
                        info["skipped_ticks"] = info.get("skipped_ticks", 0) + int(
                            msg.get("skipped_ticks") or 0
                        )
                elif msg["type"] == "error":
                    info["errors"] = info.get("errors", 0) + 1
                    key = f"error_{msg.get('code')}"
                    info[key] = info.get(key, 0) + 1
                    pending.pop(msg.get("request_id"), None)

        rt = asyncio.ensure_future(reader_task())
        start = time.perf_counter()
        step = 0
        sample = 0
        try:
            while time.perf_counter() - start < duration_s:
                due = start + step / 30.0
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
                t_cap = step / 30.0
                await ws.send(
                    wire.pack(
                        {"type": "frame", "capture_time": t_cap,
                         "jpeg": reader.jpeg(step % reader.n_frames)}
                    )
                )  # fmt: skip
                row = sample % max(1, n_rows - block)
                block_ends.append(t_cap + block / rate)
                block_sent.append(time.perf_counter())
                await ws.send(
                    wire.pack(
                        {"type": "audio", "first_sample_index": sample, "capture_time": t_cap,
                         "pcm": audio[row : row + block].tobytes()}
                    )
                )  # fmt: skip
                sample += block
                if mode == "request" and step % h == h - 1 and step > 2:
                    pending[step] = time.perf_counter()
                    await ws.send(
                        wire.pack(
                            {"type": "act", "request_id": step,
                             "observation_time": t_cap + block / rate}
                        )
                    )  # fmt: skip
                step += 1
            await asyncio.sleep(0.5)
        finally:
            rt.cancel()
            with contextlib.suppress(BaseException):
                await rt
        info["unanswered"] = info.get("unanswered", 0) + len(pending)
        info["steps"] = info.get("steps", 0) + step
        info["expected"] = info.get("expected", 0) + step // h


def start_server(env: dict[str, str], port: int, timeout_s: float = 120.0) -> subprocess.Popen:
    """`python -m ht_service.server` with `env` (its HT_* settings), ready on 127.0.0.1:`port`;
    a server that dies or is not ready in `timeout_s` raises with the end of its stderr."""
    from ht_service.server.testing import wait_ready

    proc = subprocess.Popen(
        [sys.executable, "-m", "ht_service.server"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            wait_ready(base, timeout_s=2)
            return proc
        except Exception:
            if proc.poll() is not None or time.monotonic() > deadline:
                err = proc.stderr.read().decode() if proc.poll() is not None else ""
                proc.kill()
                raise RuntimeError(f"server did not start: {err[-2000:]}") from None


def _run_robots(
    url: str, reader: Any, n: int, duration_s: float, mode: str, h: int = 2
) -> dict[str, Any]:
    """``n`` robots at once for ``duration_s``: latency percentiles, chunks, errors."""
    lat: list[float] = []
    info: dict[str, Any] = {}

    async def run() -> None:
        await asyncio.gather(
            *(_session(url, reader, duration_s, lat, info, mode, h) for _ in range(n))
        )

    asyncio.run(run())
    p50, p99 = _pct(lat, 50), _pct(lat, 99)
    return {
        "sessions": n,
        "chunks": len(lat),
        "p50_ms": p50,
        "p99_ms": p99,
        "p50_fraction_of_budget": p50 / BUDGET_MS,
        "p99_fraction_of_budget": p99 / BUDGET_MS,
        "errors": info.get("errors", 0),
        "error_codes": {k[6:]: v for k, v in info.items() if k.startswith("error_")},
        "unanswered": info.get("unanswered", 0),
        "skipped_ticks": info.get("skipped_ticks", 0),
        "chunks_expected": info.get("expected", 0),
        "server_timings_median_ms": {
            k: round(float(np.median([t.get(k, 0.0) for t in info["timings"]])), 2)
            for k in (info["timings"][0] if info.get("timings") else {})
        },
        "load_average_1min": os.getloadavg()[0],
    }


def _server_env(bundle: Path, port: int, threads: int, workers: int, **extra: str) -> dict:
    env = dict(os.environ)
    env.update(
        HT_BUNDLE=str(bundle),
        HT_HOST="127.0.0.1",
        HT_PORT=str(port),
        HT_ORT_THREADS=str(threads),
        HT_INFER_WORKERS=str(workers),
        HT_MAX_SESSIONS="64",
        # every robot admitted: the bench measures what N robots get, past capacity too
        HT_ADMISSION="0",
        **extra,
    )
    env.pop("HT_TOKEN", None)
    return env


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)
    if proc.poll() is None:
        proc.kill()


def _scrape(port: int) -> dict[str, float]:
    """The server's /metrics counters and gauges, ``name{labels}`` -> value."""
    import httpx

    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, value = line.rpartition(" ")
            with contextlib.suppress(ValueError):
                out[key] = float(value)
    return out


def _encoder_counts(before: dict[str, float], after: dict[str, float]) -> dict[str, Any]:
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


def _served(r: dict[str, Any]) -> bool:
    """Robots served: p99 within the budget and at least 95 % of the chunks answered."""
    return r["p99_ms"] <= BUDGET_MS and r["chunks"] >= 0.95 * max(1, r["chunks_expected"])


def int8_bundle(cache: Path, bundle: Path, model: str) -> Path:
    """The int8 copy of the bench bundle (``ht_service.quantize``), made once in ``cache``."""
    try:
        from ht_service.quantize import quantize_bundle
    except ImportError as exc:
        raise SystemExit(
            "--precision int8 needs ht_service.quantize.quantize_bundle, which this checkout "
            f"does not have ({exc})"
        ) from None
    out = cache / f"{model}_bundle_int8"
    if not (out / "manifest.json").is_file():
        from ht_service.synthetic import write_synthetic_dataset

        cal_dir = cache / "calibration"
        cal = sorted(cal_dir.glob("*.h5")) or write_synthetic_dataset(cal_dir, 4, seed=1)
        quantize_bundle(bundle, out, mode="int8", calibration_episodes=cal, overwrite=True)
    return out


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
            "unbatched": _summ(times["unbatched"]),
            "batched": _summ(times["batched"]),
            **_ratios("throughput_gain", times["unbatched"], times["batched"]),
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
    and the most robots each setting served (:func:`_served`)."""
    from ht_service.episodes import EpisodeReader

    configs = [(prec, b, fs) for prec in bundles for b in batching for fs in frame_skip]
    names = {
        c: f"{c[0]}, batching {c[1]}" + (f", frame skip {c[2]}" if len(frame_skip) > 1 else "")
        for c in configs
    }
    servers: dict[tuple, tuple[subprocess.Popen, int]] = {}
    try:
        for c in configs:
            port = _free_port()
            extra = {
                "HT_BATCH": "1" if c[1] == "on" else "0",
                "HT_FRAME_SKIP": "1" if c[2] == "on" else "0",
            }
            if batch_wait_ms is not None:
                extra["HT_BATCH_WAIT_MS"] = str(batch_wait_ms)
            if batch_max is not None:
                extra["HT_BATCH_MAX"] = str(batch_max)
            servers[c] = (
                start_server(_server_env(bundles[c[0]], port, threads, workers, **extra), port),
                port,
            )
        reader = EpisodeReader(episode)
        _ = reader.audio
        results: dict[str, dict[str, Any]] = {names[c]: {} for c in configs}
        for i, n in enumerate(counts):
            k = i % len(configs)
            for c in configs[k:] + configs[:k]:
                port = servers[c][1]
                before = _scrape(port)
                r = _run_robots(f"ws://127.0.0.1:{port}/v1/stream", reader, n, duration_s, mode, h)
                r["encoders"] = _encoder_counts(before, _scrape(port))
                r["throughput_chunks_per_s"] = r["chunks"] / duration_s
                r["served"] = _served(r)
                results[names[c]][str(n)] = r
    finally:
        for proc, _ in servers.values():
            _stop(proc)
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

    port = _free_port()
    proc = start_server(_server_env(bundle, port, threads, workers, HT_KEEP_WARM=keep_warm), port)
    try:
        reader = EpisodeReader(episode)
        _ = reader.audio
        url = f"ws://127.0.0.1:{port}/v1/stream"
        results = {str(n): _run_robots(url, reader, n, duration_s, mode) for n in counts}
        return {
            "budget_ms": BUDGET_MS,
            "server": {"ort_threads": threads, "infer_workers": workers, "keep_warm": keep_warm},
            "mode": mode,
            "duration_s": duration_s,
            "results": results,
        }
    finally:
        _stop(proc)


def _print_c(mode: str, floor: dict[str, Any], c: dict[str, Any]) -> None:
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ht_service.bench serve", description=__doc__)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--duration", type=float, default=8.0, help="seconds per session count")
    parser.add_argument("--sessions", default="1,4,8")
    parser.add_argument(
        "--workers", type=int, default=None,
        help="server inference workers (default: the server's, CPUs // threads)",
    )  # fmt: skip
    parser.add_argument(
        "--mode", choices=("request", "tick"), default="request",
        help="(c): the client asks for each chunk, or the server ticks every h = 2 steps",
    )  # fmt: skip
    parser.add_argument(
        "--server-threads", type=int, default=None,
        help="server ONNX Runtime threads (default: the server's, min(4, CPUs))",
    )  # fmt: skip
    parser.add_argument(
        "--keep-warm", default="off,sessions",
        help="(c): the server's HT_KEEP_WARM modes to compare (default off,sessions)",
    )  # fmt: skip
    parser.add_argument("--cache", default=None, help="folder for the exported paper bundle")
    parser.add_argument("--parts", default="abc", help="which parts to run, of abcd (default abc)")
    parser.add_argument(
        "--robots",
        default="1,2,3,4,5,6",
        help="(d): robot counts to measure each setting at (default 1,2,3,4,5,6)",
    )
    parser.add_argument(
        "--batching", default="off,on", help="(d): HT_BATCH settings to compare (default off,on)"
    )
    parser.add_argument(
        "--precision",
        default="float",
        help="(d): bundles to compare, of float,int8 (int8: made with ht_service.quantize)",
    )
    parser.add_argument(
        "--frame-skip", default="on", help="(d): HT_FRAME_SKIP settings to compare (default on)"
    )
    parser.add_argument("--h", type=int, default=2, help="(d): a chunk every h control steps")
    parser.add_argument("--batch-wait-ms", type=float, default=None, help="(d): HT_BATCH_WAIT_MS")
    parser.add_argument("--batch-max", type=int, default=None, help="(d): HT_BATCH_MAX")
    parser.add_argument(
        "--model", choices=("paper", "tiny"), default="paper",
        help="model size (tiny: a quick check of the benchmark itself)",
    )  # fmt: skip
    args = parser.parse_args(argv)

    from ht_service.synthetic import write_synthetic_dataset

    cache = Path(args.cache or Path(tempfile.gettempdir()) / "ht-bench-serve")
    cache.mkdir(parents=True, exist_ok=True)
    eps_dir = cache / "episodes"
    episodes = sorted(eps_dir.glob("*.h5")) or write_synthetic_dataset(eps_dir, 1, seed=0)
    t0 = time.perf_counter()
    net, _cfg, _norm, bundle = build_paper_bundle(cache, episodes, args.model)
    from ht_service.policy import count_parameters

    out: dict[str, Any] = {
        "model": {"config": args.model, "parameters": count_parameters(net)["total"]},
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_start": os.getloadavg()[0],
        "bundle_seconds": time.perf_counter() - t0,
    }
    if "a" in args.parts:
        out["a_ort_vs_torch"] = bench_ort_vs_torch(net, bundle, args.threads, args.reps)
    if "b" in args.parts:
        out["b_cached_tick"] = bench_cached_tick(bundle, episodes[0], args.threads, args.reps)
    if "c" in args.parts:
        counts = [int(x) for x in args.sessions.split(",") if x]
        server_threads = args.server_threads or default_threads()
        workers = args.workers or default_workers(server_threads)
        modes = [m.strip() for m in args.keep_warm.split(",") if m.strip()]
        from ht_service.server.warm import KEEP_WARM_MODES

        if not modes or any(m not in KEEP_WARM_MODES for m in modes):
            parser.error(f"--keep-warm takes modes among {KEEP_WARM_MODES}, got {args.keep_warm!r}")
        out["c"] = {}
        for m in modes:  # each mode: the floor, then the sessions, on the same machine state
            out["c"][m] = {
                "floor": bench_compute_floor(bundle, server_threads, keep_warm=m != "off"),
                "ws_sessions": bench_sessions(
                    bundle, episodes[0], counts, args.duration, server_threads, workers,
                    args.mode, keep_warm=m,
                ),
            }  # fmt: skip
    if "d" in args.parts:
        out["d_capacity"] = _part_d(parser, args, cache, bundle, episodes[0])
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"model: {args.model}, {out['model']['parameters'] / 1e6:.1f} M parameters")
    a, b = out.get("a_ort_vs_torch"), out.get("b_cached_tick")
    if not args.json and a:
        print(
            f"(a) full forward, {a['threads']} threads, median (min): torch eager "
            f"{a['torch_eager']['median_ms']:.1f} ({a['torch_eager']['min_ms']:.1f}) ms, "
            f"ONNX Runtime {a['onnxruntime']['median_ms']:.1f} "
            f"({a['onnxruntime']['min_ms']:.1f}) ms -> {a['speedup_median']:.2f}x "
            f"({a['speedup_min']:.2f}x); max abs diff {a['max_abs_diff']:.1e}"
        )
    if not args.json and b:
        print(
            f"(b) uncached forward {b['uncached_forward']['median_ms']:.1f} "
            f"({b['uncached_forward']['min_ms']:.1f}) ms, cached tick "
            f"{b['cached_tick']['median_ms']:.1f} ({b['cached_tick']['min_ms']:.1f}) ms -> "
            f"{b['ratio_median']:.2f}x ({b['ratio_min']:.2f}x) cheaper"
        )
    for m, part in ({} if args.json else out.get("c", {})).items():
        _print_c(m, part["floor"], part["ws_sessions"])
    if not args.json and "d_capacity" in out:
        _print_d(out["d_capacity"])
    return 0


def _choices(parser: Any, flag: str, raw: str, allowed: tuple[str, ...]) -> list[str]:
    got = [x.strip() for x in raw.split(",") if x.strip()]
    if not got or any(x not in allowed for x in got) or len(set(got)) != len(got):
        parser.error(f"{flag} takes distinct values among {', '.join(allowed)}, got {raw!r}")
    return got


def _part_d(parser: Any, args: Any, cache: Path, bundle: Path, episode: Path) -> dict[str, Any]:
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


def _print_d(d: dict[str, Any]) -> None:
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


if __name__ == "__main__":
    sys.exit(main())
