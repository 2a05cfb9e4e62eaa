"""Closed-loop evaluation: a policy served by the real service drives the simulated arm through
the client's streaming client, executor and safety layer (the code a robot runs).

Per episode: reset the task, open a fresh streaming session (a session's sample clock starts
with the episode), run the executor on the simulated clock with `sync=True` (the simulation
waits for the server's reply instead of running ahead, so results do not depend on this
machine's speed), stream the synthesised audio and rendered frames before every tick, stop
when the task is done or has been successful for `hold_success_s`.
"""

from __future__ import annotations

import json
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

from client.runner import add_step, record_packet
from client.sim.runner import EpisodeResult, make_safety, open_writer, summarize
from client.sim.tasks import Task


def stream_url(server: str) -> str:
    """http(s)://host:port[/] or ws(s)://... -> the WebSocket streaming endpoint."""
    url = server.rstrip("/")
    if url.startswith("http://"):
        url = "ws://" + url[len("http://") :]
    elif url.startswith("https://"):
        url = "wss://" + url[len("https://") :]
    elif not url.startswith(("ws://", "wss://")):
        raise ValueError(f"server must be an http(s):// or ws(s):// URL, got {server!r}")
    if not url.endswith("/v1/stream"):
        url += "/v1/stream"
    return url


def bundle_default_h(server: str, token: str | None = None, timeout_s: float = 10.0) -> int:
    """The served bundle's own h (`default_h` of `GET /v1/model`): what an evaluation runs
    unless told otherwise, so a bundle trained for another h is not run at a literal."""
    url = stream_url(server).removesuffix("/v1/stream")
    url = "http" + url[len("ws") :] + "/v1/model"
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        with urllib.request.urlopen(
            urllib.request.Request(url, headers=headers), timeout=timeout_s
        ) as r:
            h = json.loads(r.read())["default_h"]
    except (OSError, ValueError, KeyError) as exc:
        raise RuntimeError(f"could not read default_h from {url}: {exc}") from exc
    if isinstance(h, bool) or not isinstance(h, int) or h < 1:
        raise RuntimeError(f"{url}: default_h must be a positive int, got {h!r}")
    return h


def run_policy_episode(
    task: Task,
    seed: int,
    setting: str,
    server: str,
    *,
    token: str | None = None,
    h: int = 2,
    hold_success_s: float = 0.5,
    connect_timeout_s: float = 30.0,
    out_path: str | Path | None = None,
    on_tick=None,
    duration_s: float | None = None,
    executor_kwargs: dict | None = None,
    stream_kwargs: dict | None = None,
    robot_id: str | None = None,
    wrap_source: Callable[[Any], Any] | None = None,
    report_dropped_due: bool = False,
    rerun_path: str | Path | None = None,
    transform_packet: Callable[[Any], Any] | None = None,
) -> EpisodeResult:
    """One closed-loop episode against a running server; returns success, reward and the
    executor's counters in `metrics`. `duration_s` defaults to the task's time limit;
    `executor_kwargs` / `stream_kwargs` go to `client.executor.Executor` / `StreamClient`.

    Seams for callers that run this loop with changes (the evidence run's added latency):
    `robot_id` replaces the default `sim-<task>-<setting>-<seed>`; `wrap_source(client)`
    returns the `ChunkSource` the executor reads instead of the streaming client itself
    (audio and frames are still sent, and connection counted, on the client);
    `report_dropped_due` adds the executor's `dropped_due` counter to `metrics`; `rerun_path`
    logs the episode live to a rerun recording (client.rerun_live); `transform_packet(packet)`
    replaces each sensor packet before it is streamed, recorded or logged (the evidence run's
    shuffled-audio control)."""
    from client.executor import Executor
    from client.stream import StreamClient

    task.reset(seed, setting)
    safety = make_safety(task)
    sens = task.sensors
    client = StreamClient(
        stream_url(server),
        audio_rate_hz=sens.audio_rate_hz,
        audio_channels=sens.audio_channels,
        audio_dtype=sens.audio_dtype,
        camera_rate_hz=sens.camera_rate_hz,
        token=token,
        robot_id=f"sim-{task.name}-{setting}-{seed}" if robot_id is None else robot_id,
        **(stream_kwargs or {}),
    )
    writer = open_writer(Path(out_path), task, {"policy_server": server}) if out_path else None
    dt = 1.0 / task.arm.control_rate_hz
    success_for = [0.0]

    executor: Executor | None = None
    live = None
    if rerun_path is not None:
        from client.rerun_live import LiveRecording

        live = LiveRecording(
            rerun_path, name=f"sim-{task.name}-{setting}-{seed}", audio_rate_hz=sens.audio_rate_hz
        )

    def before_tick(_t: float) -> None:
        packet = sens.poll()
        if transform_packet is not None:
            packet = transform_packet(packet)
        client.send_packet(packet)
        if live is not None:
            live.log_packet(packet)
        if executor is not None:
            executor.note_inputs(packet, sens.audio_rate_hz)
        if writer is not None:
            record_packet(writer, packet)

    def tick_hook(info) -> None:
        if writer is not None:
            add_step(writer, info.time_s, info.state, info.action)
        if live is not None:
            live.log_tick(info)
        if on_tick is not None:
            on_tick(info)

    def should_stop() -> bool:
        success_for[0] = success_for[0] + dt if task.success() else 0.0
        return success_for[0] >= hold_success_s or task.done()

    t_wall = time.monotonic()
    try:
        if writer is not None:
            writer.__enter__()
        client.start()
        if not client.wait_connected(connect_timeout_s):
            raise RuntimeError(
                f"could not connect to {stream_url(server)} in {connect_timeout_s} s"
            )
        kwargs = {"sync": True, **(executor_kwargs or {})}
        source = client if wrap_source is None else wrap_source(client)
        executor = Executor(safety, source, task.clock, h=h, on_tick=tick_hook, **kwargs)
        stats = executor.run(
            duration_s=task.max_duration_s if duration_s is None else duration_s,
            before_tick=before_tick,
            should_stop=should_stop,
        )
        success, reward = task.success(), task.reward()
        path = str(writer.finish(success=success, reward=reward)) if writer is not None else None
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        client.close()
        safety.stop("episode end")
        if live is not None:
            live.close()
    lat = stats.latency_quantile_s(0.5)
    rtt50, rtt95 = client.stats.rtt_quantile_ms(0.5), client.stats.rtt_quantile_ms(0.95)
    metrics = {
        **task.metrics(),
        "executed": stats.executed,
        "dropped_late": stats.dropped_late,
        **({"dropped_due": stats.dropped_due} if report_dropped_due else {}),
        "stale_replies": stats.stale_replies,
        "requests": stats.requests,
        "starved_ticks": stats.starved_ticks,
        "connects": client.stats.connects,
        "latency_p50_s": None if lat is None else round(lat, 4),
        # wall-clock request -> chunk round trips of the streaming client (its last 200)
        "rtt_wall_p50_ms": None if rtt50 is None else round(rtt50, 2),
        "rtt_wall_p95_ms": None if rtt95 is None else round(rtt95, 2),
        "safety_interventions": dict(safety.interventions),
        "wall_s": round(time.monotonic() - t_wall, 2),
    }
    return EpisodeResult(
        task.name, setting, int(seed), success, reward, stats.ticks, task.sim.time, metrics, path
    )


def evaluate(
    task: Task,
    server: str,
    n: int,
    settings: tuple[str, ...] = ("train", "test"),
    *,
    seed: int = 1000,
    token: str | None = None,
    h: int | None = None,
    out_dir: str | Path | None = None,
    duration_s: float | None = None,
    log=None,
    rerun_dir: str | Path | None = None,
) -> dict:
    """n closed-loop episodes per setting (seeds seed .. seed+n-1, the same hidden geometry in
    each setting); returns a JSON-able report with the per-episode results. `h` None: the
    served bundle's `default_h`."""
    if h is None:
        h = bundle_default_h(server, token)
    results: list[EpisodeResult] = []
    for setting in settings:
        for k in range(n):
            path = None
            if out_dir is not None:
                path = Path(out_dir) / f"{task.name}_{setting}_{seed + k:05d}.h5"
            r = run_policy_episode(
                task,
                seed + k,
                setting,
                server,
                token=token,
                h=h,
                out_path=path,
                duration_s=duration_s,
                rerun_path=(
                    None
                    if rerun_dir is None
                    else Path(rerun_dir) / f"{task.name}_{setting}_{seed + k:05d}.rrd"
                ),
            )
            results.append(r)
            if log is not None:
                log(json.dumps(r.to_dict()))
    return {
        "task": task.name,
        "server": server,
        "h": h,
        "per_setting": summarize(results),
        "episodes": [r.to_dict() for r in results],
    }
