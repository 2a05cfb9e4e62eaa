"""Test helpers: a real uvicorn server on 127.0.0.1 in a thread, polling /readyz, a tiny bundle
of the project's real network (needs torch: so it lives here, not in the serving package, which
never imports torch) and the messages a robot streams for an episode file.

with serve_in_thread(create_app(Settings(bundle=path))) as base_url:
    httpx.get(base_url + "/healthz")
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from typing import Any

__all__ = ["episode_messages", "make_tiny_bundle", "serve_in_thread", "wait_ready"]


@contextlib.contextmanager
def serve_in_thread(
    app: Any, host: str = "127.0.0.1", ws_max_size: int = 16 * 1024 * 1024, timeout_s: float = 30.0
) -> Iterator[str]:
    """Run ``app`` under uvicorn on a free port; yields ``http://host:port``."""
    import uvicorn

    config = uvicorn.Config(
        app,
        host=host,
        port=0,
        log_level="warning",
        ws_max_size=ws_max_size,
        lifespan="on",
        access_log=False,
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="ht-test-uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive():
            raise RuntimeError("uvicorn exited during startup (see the log above)")
        if time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError(f"uvicorn did not start within {timeout_s} s")
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def wait_ready(base_url: str, token: str | None = None, timeout_s: float = 30.0) -> dict:
    """Poll /readyz until it answers 200; returns its JSON."""
    import httpx

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        try:
            r = httpx.get(base_url + "/readyz", headers=headers, timeout=5)
        except httpx.TransportError as exc:  # not listening yet
            last = repr(exc)
            time.sleep(0.1)
            continue
        if r.status_code == 200:
            return r.json()
        last = r.text
        time.sleep(0.05)
    raise RuntimeError(f"server not ready after {timeout_s} s: {last}")


def make_tiny_bundle(
    out_dir: Any,
    check_episodes: Any = (),
    *,
    variant: str = "scratch",
    seed: int = 0,
) -> tuple[Any, Any, Any, Any]:
    """A bundle of P's real ``PolicyNet`` (``ModelConfig.tiny()``, random weights, non-trivial
    action and audio normalisation), exported and checked. Needs torch. The default variant is
    ``scratch`` (the paper's network with a random audio encoder): random weights are never
    labelled ``avid``; the manifest's ``weights`` says ``random`` for every encoder.

    Returns ``(net, cfg, norm, bundle_path)`` so tests can compare served actions with torch.
    """
    import numpy as np
    import torch

    from ht_service.export import export_bundle
    from ht_service.frontend import FrontendConfig
    from ht_service.policy import ModelConfig, Normalization, PolicyNet
    from ht_service.policy.provenance import part

    torch.manual_seed(seed)
    cfg = ModelConfig.tiny(variant=variant)
    net = PolicyNet(cfg).eval()
    rng = np.random.default_rng(seed)
    fc = FrontendConfig.preset(cfg.audio_preset)
    mean = rng.normal(-30.0, 5.0, fc.n_bins)
    std = rng.uniform(5.0, 15.0, fc.n_bins)
    fc = fc.with_normalization(mean, std)
    norm = Normalization(
        action_mean=rng.normal(0, 0.002, 6),
        action_std=rng.uniform(0.002, 0.02, 6),
        audio_mean=mean if cfg.has_audio else None,
        audio_std=std if cfg.has_audio else None,
        frontend=fc.to_dict() if cfg.has_audio else None,
    )
    path = export_bundle(
        net,
        cfg,
        norm,
        out_dir,
        check_episodes=list(check_episodes),
        training={
            "test_bundle": True,
            "weights": {
                "vision": part("random"),
                "audio": part("random") if cfg.has_audio else None,
            },
        },
        overwrite=True,
    )
    return net, cfg, norm, path


def episode_messages(reader: Any, t_end: float, t_start: float = -float("inf")) -> list[dict]:
    """The ``audio`` and ``frame`` messages a robot would have streamed for an episode file,
    in capture-time order, for capture times in ``[t_start, t_end]``.

    Audio blocks are the recorded blocks (cut at the sample captured at ``t_end``), sent as raw
    PCM with their device sample index and capture time.
    """
    first = reader.first_sample_counter
    idx = reader.audio_sample_index
    times = reader.audio_capture_time_s
    end_row = max(0, min(reader.sample_at_time(t_end), reader.n_audio_samples))
    events: list[tuple[float, int, dict]] = []
    for k in range(len(idx)):
        row0 = int(idx[k] - first)
        row1 = int(idx[k + 1] - first) if k + 1 < len(idx) else reader.n_audio_samples
        row1 = min(row1, end_row)
        if row0 >= row1 or float(times[k]) < t_start:
            continue
        events.append(
            (
                float(times[k]),
                0,
                {
                    "type": "audio",
                    "first_sample_index": int(idx[k]),
                    "capture_time": float(times[k]),
                    "pcm": reader.audio[row0:row1].tobytes(),
                },
            )
        )
    for i, t in enumerate(reader.frame_times_s):
        if t_start <= t <= t_end + 1e-9:
            events.append(
                (float(t), 1, {"type": "frame", "capture_time": float(t), "jpeg": reader.jpeg(i)})
            )
    events.sort(key=lambda e: (e[0], e[1]))
    return [e[2] for e in events]
