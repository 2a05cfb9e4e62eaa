"""Failover time behind HAProxy, measured: ``python -m ht_service.scale.failover_bench``.

Starts two ``uvicorn ht_service:app`` replicas (the default bundle, or ``HT_BUNDLE``) on
127.0.0.1 and HAProxy with the configuration ``ht serve haproxy-config`` writes (its defaults:
checks every 500 ms, 2 failures), streams one robot with the real client (``client.stream``)
from a synthetic episode at 30 Hz, asking for a chunk whenever none is pending, and then, per
run, either SIGKILLs the replica holding the session (``kill``: the process dies, its sockets
close) or SIGSTOPs it (``hang``: its sockets stay open, nothing answers). It reports the time
from the signal to the first chunk from the other replica, whether the pending request was
re-sent or expired, and the client's counters; the stopped or killed replica is then replaced
by a fresh one on its port before the next run. Needs the ``haproxy`` binary (Debian's package).

Results depend on the machine and what else runs on it; the output records the load average.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["main"]


def _start_replica(port: int, log: Path) -> subprocess.Popen:
    env = {**os.environ, "HT_KEEP_WARM": "off", "HT_CAPACITY": os.environ.get("HT_CAPACITY", "4")}
    return subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "ht_service:app", "--host", "127.0.0.1",
         "--port", str(port), "--log-level", "warning"],
        env=env, stdout=log.open("ab"), stderr=subprocess.STDOUT,
    )  # fmt: skip


def _until(pred: Any, timeout_s: float, what: str, step: Any = None) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        with contextlib.suppress(Exception):
            if pred():
                return
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        if step is not None:
            step()
        time.sleep(1 / 30)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="failovers per mode")
    ap.add_argument("--modes", default="kill,hang", help="kill, hang or both")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in ("kill", "hang") for m in modes):
        ap.error(f"--modes takes kill and/or hang, got {args.modes!r}")
    if args.runs < 1:
        ap.error("--runs must be at least 1")
    haproxy = shutil.which("haproxy")
    if haproxy is None:
        print("failover_bench: the haproxy binary is not installed", file=sys.stderr)
        return 2

    import httpx

    from client.clocks import WallClock
    from client.sources.replay import EpisodeReplay
    from client.stream import StreamClient
    from ht_service.evidence.server import free_port
    from ht_service.scale.haproxy import (
        HAProxyOptions,
        parse_replicas,
        render_config,
        server_status,
    )
    from ht_service.synthetic import write_synthetic_dataset

    tmp = Path(tempfile.mkdtemp(prefix="ht-failover-"))
    ports = [free_port(), free_port()]
    procs = {p: _start_replica(p, tmp / f"replica-{p}.log") for p in ports}
    front, sock = free_port(), tmp / "haproxy.sock"
    options = HAProxyOptions(bind=f"127.0.0.1:{front}", stats_socket=str(sock))
    reps = parse_replicas([f"127.0.0.1:{p}" for p in ports])
    (tmp / "haproxy.cfg").write_text(render_config(reps, options))
    n_steps = 30 * (20 + 8 * args.runs * len(modes))  # enough replay for every run
    episode = write_synthetic_dataset(tmp / "eps", 1, seed=3, n_steps=n_steps)[0]
    http = httpx.Client(timeout=5.0)
    proxy = client = replay = None
    results: dict[str, list[dict[str, Any]]] = {m: [] for m in modes}
    try:
        for p in ports:
            _until(lambda p=p: http.get(f"http://127.0.0.1:{p}/readyz").status_code == 200,
                   120, f"replica on {p}")  # fmt: skip
        proxy = subprocess.Popen(
            [haproxy, "-db", "-f", str(tmp / "haproxy.cfg")],
            stdout=(tmp / "haproxy.log").open("wb"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        _until(lambda: set(server_status(sock).values()) == {"UP"}, 20, "both replicas UP")
        clock = WallClock()
        replay = EpisodeReplay(episode, clock, start_s=clock.now() - 2.5)
        m = replay.reader.meta
        client = StreamClient(
            f"ws://127.0.0.1:{front}/v1/stream", audio_rate_hz=m["audio_rate_hz"],
            audio_channels=m["audio_channels"], audio_dtype=m["audio_dtype"],
            camera_rate_hz=m["camera_rate_hz"], robot_id="bench-robot",
        ).start()  # fmt: skip
        if not client.wait_connected(20):
            raise RuntimeError(f"the client did not connect: {client.fatal_error}")
        answered: list[tuple[float, str | None]] = []
        outstanding: list[int] = []

        def step() -> None:
            client.send_packet(replay.poll())
            if not outstanding:
                outstanding.append(client.request(clock.now()))
            if client.poll():
                answered.append((time.monotonic(), client.stats.replicas[-1]))
                outstanding.clear()
            if client.take_failed():
                outstanding.clear()

        _until(lambda: len(answered) >= 30, 30, "30 chunks", step)
        for mode in modes:
            for _ in range(args.runs):
                holder = client.stats.replicas[-1]  # where the session is now
                pid = int(str(holder).rsplit(":", 1)[1])
                port = next(p for p, proc in procs.items() if proc.pid == pid)
                before = client.stats.expired_on_reconnect, len(answered), client.stats.requests
                os.kill(pid, signal.SIGKILL if mode == "kill" else signal.SIGSTOP)
                t0 = time.monotonic()
                _until(lambda t0=t0, h=holder: any(t > t0 and r != h for t, r in answered),
                       30, "a chunk from the other replica", step)  # fmt: skip
                first = next(t for t, r in answered if t > t0 and r != holder)
                results[mode].append(
                    {"seconds": first - t0,
                     "pending_expired": client.stats.expired_on_reconnect - before[0]}
                )  # fmt: skip
                # replace it, and wait until HAProxy has seen it go and the new one come: a
                # status read too early still says UP for the dead one
                name = f"replica{ports.index(port)}"
                _until(lambda n=name: server_status(sock)[n].startswith("DOWN"), 30, "DOWN", step)
                old = procs[port]
                with contextlib.suppress(ProcessLookupError):
                    os.kill(old.pid, signal.SIGKILL)
                old.wait(10)
                procs[port] = _start_replica(port, tmp / f"replica-{port}.log")
                _until(lambda p=port: http.get(f"http://127.0.0.1:{p}/readyz").status_code
                       == 200, 120, "the new replica ready", step)  # fmt: skip
                _until(lambda: set(server_status(sock).values()) == {"UP"}, 30, "both UP", step)
        stats = client.stats
        counters = {
            "requests": stats.requests,
            "chunks": stats.chunks,
            "expired_on_reconnect": stats.expired_on_reconnect,
            "stale_replies": stats.stale_replies,
            "connects": stats.connects,
            "errors": dict(stats.errors),
        }
    finally:
        if client is not None:
            client.close()
        if replay is not None:
            replay.close()
        if proxy is not None:
            proxy.terminate()
            proxy.wait(10)
        for proc in procs.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGCONT)
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(10)
        shutil.rmtree(tmp, ignore_errors=True)
    summary = {
        mode: {
            "runs": len(rs),
            "median_s": statistics.median(r["seconds"] for r in rs),
            "min_s": min(r["seconds"] for r in rs),
            "max_s": max(r["seconds"] for r in rs),
            "pending_expired": sum(r["pending_expired"] for r in rs),
        }
        for mode, rs in results.items()
    }
    out = {
        "config": {"check_interval_ms": options.check_interval_ms, "fall": options.fall},
        "load_average": os.getloadavg(),
        "failover": summary,
        "runs": results,
        "client": counters,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"load average {out['load_average']}")
        for mode, s in summary.items():
            print(
                f"{mode}: signal -> first chunk from the other replica: median "
                f"{s['median_s']:.3f} s (min {s['min_s']:.3f}, max {s['max_s']:.3f}) over "
                f"{s['runs']} runs; pending request failed and asked afresh in "
                f"{s['pending_expired']}"
            )
        print(f"client: {counters}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
