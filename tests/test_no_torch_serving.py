"""The serving and robot-client paths never import torch (torch is for training and export).

A fresh interpreter with ``sys.modules["torch"] = None`` (any ``import torch`` then raises)
imports the server app and the streaming client, starts the real server on 127.0.0.1 (the
committed default bundle: ONNX Runtime, the start-up cost measurement, admission) and streams one
robot's frames and audio over a WebSocket to a chunk, so the imports done lazily inside the
request paths run too.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent

GUARD = 'import sys\nsys.modules["torch"] = None  # "import torch" raises from here on\n'

SERVE = r"""
sys.path.insert(0, TESTS)
import ht_service.server.app
import client.stream

import json

import httpx
import numpy as np
import websockets.sync.client as wsc

from ht_service import wire
from ht_service.imaging import encode_jpeg
from ht_service.server.app import create_app
from ht_service.server.settings import Settings
from server_helpers import serve_in_thread, wait_ready

rng = np.random.default_rng(0)
jpeg = encode_jpeg(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
with serve_in_thread(create_app(Settings(keep_warm="off"))) as url:
    ready = wait_ready(url)
    variant = httpx.get(url + "/v1/model").json()["variant"]
    with wsc.connect("ws://" + url.split("://")[1] + "/v1/stream") as ws:
        ws.send(wire.pack({"type": "hello", "protocol": 1, "audio_channels": 4,
                           "audio_rate_hz": 32000, "audio_dtype": "int16",
                           "camera_rate_hz": 30.0}))
        assert wire.unpack(ws.recv())["type"] == "welcome"
        block = np.zeros((1067, 4), np.int16)
        for i in range(8):
            ws.send(wire.pack({"type": "frame", "capture_time": i / 30, "jpeg": jpeg}))
            ws.send(wire.pack({"type": "audio", "first_sample_index": i * 1067,
                               "capture_time": i / 30, "pcm": block.tobytes()}))
        ws.send(wire.pack({"type": "act", "request_id": 1, "observation_time": 8 / 30}))
        reply = wire.unpack(ws.recv())
print(json.dumps({
    "ready": ready["ready"], "variant": variant, "reply": reply["type"],
    "actions": np.asarray(reply.get("actions", [])).shape,
    "torch_loaded": sys.modules.get("torch") is not None,
}))
"""


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", f"TESTS = {str(TESTS)!r}\n" + code],
        capture_output=True,
        text=True,
        timeout=180,
    )


def test_the_guard_stops_torch() -> None:
    r = _run(GUARD + "import torch\n")
    assert r.returncode != 0 and "torch" in r.stderr, r.stderr[-2000:]


def test_server_and_streaming_client_run_without_torch() -> None:
    r = _run(GUARD + SERVE)
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["ready"] is True and out["variant"]
    assert out["reply"] == "chunk", out
    assert len(out["actions"]) == 2 and out["actions"][1] == 6  # (H, 6) actions
    assert out["torch_loaded"] is False
