"""What the serving benchmarks of ``python -m ht_service.bench serve`` share: the bench bundle
(``ModelConfig.paper()`` with random weights, exported once into a cache folder, and its int8
copy), percentile summaries, and the live pieces of (c) and (d): a robot streaming to a real
server process, the server started and stopped, its /metrics read."""

from __future__ import annotations

import asyncio
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "BUDGET_MS", "build_paper_bundle", "int8_bundle", "pct", "ratios", "robot_session",
    "run_robots", "scrape_metrics", "server_env", "start_server", "stop_server", "summarize",
]  # fmt: skip

BUDGET_MS = 2 / 30.0 * 1e3  # h = 2 steps at 30 Hz


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def summarize(xs: list[float]) -> dict[str, float]:
    return {"median_ms": pct(xs, 50), "min_ms": min(xs), "p90_ms": pct(xs, 90), "n": len(xs)}


def ratios(key: str, slow: list[float], fast: list[float]) -> dict[str, float]:
    """How many times faster ``fast`` ran than ``slow``: median over median, best over best."""
    return {f"{key}_median": pct(slow, 50) / pct(fast, 50), f"{key}_min": min(slow) / min(fast)}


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


async def robot_session(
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
    """`python -m ht_service.server` with `env` (its HT_* settings), ready on 127.0.0.1:`port`
    (its /readyz answers 200); a server that dies or is not ready in `timeout_s` raises with the
    end of its stderr."""
    import httpx

    proc = subprocess.Popen(
        [sys.executable, "-m", "ht_service.server"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    url = f"http://127.0.0.1:{port}/readyz"
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None or time.monotonic() > deadline:
            err = proc.stderr.read().decode() if proc.poll() is not None else ""
            proc.kill()
            raise RuntimeError(f"server did not start: {err[-2000:]}")
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(url, timeout=5).status_code == 200:
                return proc
        time.sleep(0.1)


def run_robots(
    url: str, reader: Any, n: int, duration_s: float, mode: str, h: int = 2
) -> dict[str, Any]:
    """``n`` robots at once for ``duration_s``: latency percentiles, chunks, errors."""
    lat: list[float] = []
    info: dict[str, Any] = {}

    async def run() -> None:
        await asyncio.gather(
            *(robot_session(url, reader, duration_s, lat, info, mode, h) for _ in range(n))
        )

    asyncio.run(run())
    p50, p99 = pct(lat, 50), pct(lat, 99)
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


def server_env(bundle: Path, port: int, threads: int, workers: int, **extra: str) -> dict:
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


def stop_server(proc: subprocess.Popen) -> None:
    proc.terminate()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)
    if proc.poll() is None:
        proc.kill()


def scrape_metrics(port: int) -> dict[str, float]:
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
