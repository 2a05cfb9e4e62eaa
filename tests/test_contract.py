"""The wire contract (client/contract.py): one definition of every message, limit and
convention, used by the server's validation and the robot side's checks."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hostile_tools import hello

from client import contract
from ht_service import wire

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BUNDLE = ROOT / "ht_service/data/default_bundle"

HELLO = hello()  # the hostile suite's valid hello


def _problem(model, data, context=None):
    with pytest.raises(contract.ValidationError) as info:
        model.model_validate(data, context=context)
    return contract.problem(info.value, model)


def test_the_contract_imports_no_server_code_and_nothing_heavy() -> None:
    code = (
        "import sys, client.contract\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in "
        "('ht_service', 'fastapi', 'starlette', 'uvicorn', 'onnxruntime', 'torch', 'h5py')]\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_hello_errors_name_the_field_the_limit_and_the_status() -> None:
    nan, no_rate = float("nan"), {k: v for k, v in HELLO.items() if k != "audio_rate_hz"}
    cases = [
        (dict(HELLO, protocol=2), "protocol", "version 2 is not supported (server speaks 1)", True),
        (dict(HELLO, audio_rate_hz=5), "audio_rate_hz", "must be in 8000..192000, got 5", True),
        (dict(HELLO, audio_rate_hz=32000.0), "audio_rate_hz", "must be an int, got float", False),
        (dict(HELLO, audio_rate_hz=True), "audio_rate_hz", "must be an int, got bool", False),
        (dict(HELLO, audio_channels=17), "audio_channels", "must be in 1..16, got 17", True),
        (
            dict(HELLO, audio_dtype="float64"),
            "audio_dtype",
            "must be one of ['int16', 'uint16', 'int32', 'float32'], got 'float64'",
            True,
        ),
        (dict(HELLO, camera_rate_hz=nan), "camera_rate_hz", "must be finite, got nan", True),
        (dict(HELLO, camera_rate_hz=241.0), "camera_rate_hz",
         "must be in 0.001..240.0, got 241.0", True),
        (dict(HELLO, mic_latency_s=1.5), "mic_latency_s", "must be in 0.0..1.0, got 1.5", True),
        (dict(HELLO, h=9), "h", "must be an int in 1..8 (the horizon), got 9", True),
        (dict(HELLO, channel_mask=[True]), "channel_mask", "has 1 entries for 4 channels", True),
        (dict(HELLO, channel_mask=[False] * 4), "channel_mask", "masks every channel", True),
        (dict(HELLO, robot_id="r" * 129), "robot_id",
         "must be at most 128 characters, got 129", False),
        (no_rate, "audio_rate_hz", "is required", False),
    ]  # fmt: skip
    for data, field, message, invalid in cases:
        p = _problem(contract.Hello, data, {"horizon": 8})
        assert p == (field, message, invalid), (data, p)
    # unknown fields are ignored (a newer client may add some); h defaults to the bundle's
    ok = contract.Hello.model_validate(dict(HELLO, future_field=[1, 2]), context={"horizon": 8})
    assert ok.h is None and ok.mode == "request" and not hasattr(ok, "future_field")


def test_messages_and_bodies_use_the_same_bounds() -> None:
    p = _problem(contract.AudioMessage, {"type": "audio", "first_sample_index": -1,
                                         "capture_time": 0.0, "pcm": b""})  # fmt: skip
    assert p == ("first_sample_index", f"must be in 0..{2**62}, got -1", True)
    p = _problem(
        contract.FrameMessage, {"type": "frame", "capture_time": float("inf"), "jpeg": b"x"}
    )
    assert p == ("capture_time", "must be finite, got inf", True)
    p = _problem(contract.FrameMessage, {"type": "frame", "capture_time": 1.0})
    assert p == ("frame", "give exactly one of 'jpeg' and 'image'", False)
    p = _problem(contract.ActMessage, {"type": "act", "request_id": "x" * 129})
    assert p == ("request_id", "must be at most 128 characters, got 129", False)
    p = _problem(contract.ActRequest, {"audio_rate_hz": 7999, "frames": []})
    assert p == ("audio_rate_hz", "must be in 8000..192000, got 7999", True)
    p = _problem(contract.ActRequest, {"audio_rate_hz": 8000, "frames": [], "pcm": b""})
    assert p == ("audio_channels", "is required", False)
    p = _problem(
        contract.ActMeta, {"audio_rate_hz": 8000, "audio_channels": 0, "audio_dtype": "int16"}
    )
    assert p == ("audio_channels", "must be in 1..16, got 0", True)
    p = _problem(contract.ScoreRequest, {"episodes": ["a"], "stride": 0})
    assert p == ("stride", "must be in 1..10000, got 0", True)
    # the one definition each side reads
    assert wire.ALLOWED_DTYPES is contract.WIRE_DTYPES
    assert wire.DEFAULT_MAX_BYTES == contract.MAX_MESSAGE_BYTES == 4 * 1024 * 1024
    assert set(contract.AUDIO_DTYPES) <= contract.WIRE_DTYPES


def test_a_chunk_is_checked_for_shape_finite_actions_and_rows() -> None:
    base = {"type": "chunk", "request_id": 3, "observation_time": 1.0, "horizon": 8,
            "actions": np.zeros((8, 6), np.float32)}  # fmt: skip
    assert contract.Chunk.model_validate(base).actions.shape == (8, 6)
    bad = np.zeros((8, 6), np.float32)
    bad[3, 2] = np.nan
    cases = {
        "nan": (dict(base, actions=bad), "holds NaN or infinite values"),
        "shape": (dict(base, actions=np.zeros((8, 5), np.float32)), "must be a float (H, 6)"),
        "rows": (dict(base, actions=np.zeros((7, 6), np.float32)), "has 7 rows for the horizon 8"),
        "list": (dict(base, actions=[[0.0] * 6] * 8), "must be an array"),
    }
    for name, (data, text) in cases.items():
        p = _problem(contract.Chunk, data)
        assert p.field == "actions" and text in p.message, (name, p)
    assert _problem(contract.Chunk, dict(base, skipped_ticks=-1)).field == "skipped_ticks"


def _served_welcome_and_chunk(url: str) -> tuple[dict, dict]:
    import websockets
    from hostile_tools import rgb_jpeg

    async def go() -> tuple[dict, dict]:
        async with websockets.connect(url.replace("http", "ws") + "/v1/stream") as ws:
            await ws.send(wire.pack(dict(HELLO, mic_latency_s=0.0)))
            welcome = wire.unpack(await ws.recv())
            jpeg = rgb_jpeg()
            for i in range(4):
                await ws.send(wire.pack({"type": "frame", "capture_time": i * 0.5, "jpeg": jpeg}))
            pcm = np.zeros((32000, 4), np.int16).tobytes()  # 1 s blocks (the welcome's limit)
            for k in range(3):
                await ws.send(wire.pack({"type": "audio", "first_sample_index": k * 32000,
                                         "capture_time": float(k), "pcm": pcm}))  # fmt: skip
            await ws.send(wire.pack({"type": "act", "request_id": 5, "observation_time": 1.5}))
            while (msg := wire.unpack(await ws.recv()))["type"] != "chunk":
                pass
            await ws.send(wire.pack({"type": "bye"}))
            return welcome, msg

    return asyncio.run(go())


def test_the_server_sends_exactly_the_contract_messages() -> None:
    """A real welcome and chunk from a live server validate and carry no field the contract
    does not name; /v1/model reports the contract's protocol version."""
    import httpx
    from server_helpers import serve_in_thread, wait_ready

    from ht_service.server.app import create_app
    from ht_service.server.settings import Settings

    with serve_in_thread(create_app(Settings(keep_warm="off"))) as url:
        wait_ready(url)
        welcome, chunk = _served_welcome_and_chunk(url)
        model = httpx.get(url + "/v1/model").json()
    w = contract.Welcome.model_validate(welcome)
    assert w.protocol == contract.PROTOCOL_VERSION == model["serving"]["protocol"]
    assert set(welcome) == set(contract.Welcome.model_fields)
    c = contract.Chunk.model_validate(chunk)
    assert c.request_id == 5 and c.actions.shape == (w.horizon, 6) and c.h == w.h
    assert set(chunk) == set(contract.Chunk.model_fields)


def test_the_robot_side_refuses_a_bad_welcome_and_counts_a_bad_chunk() -> None:
    """client.stream validates the welcome (a wrong protocol is fatal, naming the field) and
    every chunk (NaN actions fail the request as bad_chunk; the session goes on)."""
    import websockets
    from live_service import free_port

    from client.stream import StreamClient, _Request

    port = free_port()
    loop = asyncio.new_event_loop()
    started = threading.Event()

    async def handler(ws) -> None:
        await ws.recv()  # hello
        await ws.send(wire.pack({"type": "welcome", "protocol": 2, "session_id": "s1"}))
        await asyncio.sleep(1.0)

    async def serve() -> None:
        async with websockets.serve(handler, "127.0.0.1", port):
            started.set()
            await asyncio.sleep(10)

    thread = threading.Thread(target=lambda: loop.run_until_complete(serve()), daemon=True)
    thread.start()
    assert started.wait(5)
    client = StreamClient(f"ws://127.0.0.1:{port}/v1/stream", audio_rate_hz=32000,
                          audio_channels=4, audio_dtype="int16", camera_rate_hz=30.0)  # fmt: skip
    with client:
        deadline = time.monotonic() + 5
        while client.fatal_error is None and time.monotonic() < deadline:
            time.sleep(0.02)
    assert client.fatal_error is not None
    assert "bad welcome: protocol" in client.fatal_error, client.fatal_error

    c = StreamClient("ws://127.0.0.1:1/v1/stream", audio_rate_hz=32000, audio_channels=4,
                     audio_dtype="int16", camera_rate_hz=30.0)  # fmt: skip
    actions = np.zeros((8, 6), np.float32)
    actions[0, 0] = np.inf
    c._latest = _Request(1, 0.5)
    c._on_chunk({"type": "chunk", "request_id": 1, "observation_time": 0.5, "actions": actions})
    assert c.stats.errors["bad_chunk"] == 1 and c.take_failed() == [1] and c.poll() == []
    c._latest = _Request(2, 0.6)
    c._on_chunk({"type": "chunk", "request_id": 2, "observation_time": 0.6,
                 "actions": np.ones((8, 6), np.float32), "control_dt_s": 1 / 30})  # fmt: skip
    [chunk] = c.poll()
    assert chunk.request_id == 2 and chunk.actions[0, 0] == 1.0 and c.stats.chunks == 1


def test_the_default_bundle_manifest_loads_as_the_typed_manifest() -> None:
    raw = json.loads((DEFAULT_BUNDLE / "manifest.json").read_text())
    m = contract.BundleManifest.model_validate(raw)
    assert (
        m.schema_version == contract.MANIFEST_SCHEMA_VERSION and m.format == contract.BUNDLE_FORMAT
    )
    assert m.horizon == raw["horizon"] and m.model_config_ == raw["model_config"]
    assert m.frame_offsets == raw["frame_offsets"] and tuple(m.action_dims) == contract.ACTION_DIMS
    # keys the model does not name are kept (weights, created_unix_s, ...)
    dumped = m.model_dump(by_alias=True, exclude_unset=True)
    assert set(dumped) == set(raw)
    for bad, text in [
        (dict(raw, schema_version=2), "schema_version 2 is not supported (this server reads 1)"),
        (dict(raw, default_h=raw["horizon"] + 1), "default_h"),
        (dict(raw, frame_offsets=[0, -15]), "frame_offsets must be ascending"),
        (dict(raw, precision={"mode": "int4"}), "precision.mode must be one of"),
    ]:
        from ht_service.bundle import BundleError, validate_manifest

        with pytest.raises(BundleError, match=re.escape(text)):
            validate_manifest(bad)


def test_a_manifest_from_the_exporter_loads_as_the_typed_manifest(tmp_path) -> None:
    """A bundle written by today's export path (ht_service.export via make_tiny_bundle)."""
    pytest.importorskip("torch")
    from server_helpers import make_tiny_bundle

    from ht_service.bundle import load_manifest

    path = make_tiny_bundle(tmp_path / "b", seed=3)[3]
    raw = load_manifest(path)
    m = contract.BundleManifest.model_validate(raw)
    assert (
        m.uses_audio and m.audio_dim == raw["audio_dim"] and set(m.graphs) >= {"vision", "fusion"}
    )
    assert (
        m.files[m.graphs["fusion"].file].sha256
        == raw["files"][raw["graphs"]["fusion"]["file"]]["sha256"]
    )
    assert m.control_rate_hz == raw["control_rate_hz"] and m.default_h <= m.horizon


def test_the_contract_benchmark_runs_and_reports_ratios() -> None:
    from ht_service.bench.contract import run

    r = run(reps=20)
    for name in ("chunk", "hello"):
        e = r["messages"][name]
        assert e["bytes"] > 0 and e["median_us"]["pydantic"] > 0
        assert e["pydantic_over_untyped"] > 0


def test_the_wire_numbers_are_defined_only_in_the_contract() -> None:
    """The protocol version, the headers, the 4 MiB default and the audio rate bound appear in
    no other Python source of the server or the robot side."""
    patterns = {
        "protocol version": re.compile(r"^\s*PROTOCOL_VERSION\s*=", re.M),
        "affinity header": re.compile(r"[\"']X-HT-Robot[\"']", re.I),
        "replica header": re.compile(r"[\"']X-HT-Replica[\"']", re.I),
        "4 MiB": re.compile(r"4\s*\*\s*1024\s*\*\s*1024|4\s*<<\s*20|4194304"),
        "audio rate bound": re.compile(r"\b192_?000\b"),
        "audio dtypes": re.compile(
            r"\(\s*\"int16\",\s*\"uint16\",\s*\"int32\",\s*\"float32\"\s*\)"
        ),
    }
    # the capture dtype tuple still has copies outside the serving path (the episode file
    # writer, the frontend binding, the capture health check); none may be added
    dtype_copies = {"ht_service/episodes.py", "ht_service/frontend.py", "client/sources/health.py"}
    found: dict[str, set[str]] = {name: set() for name in patterns}
    for path in [*ROOT.glob("ht_service/**/*.py"), *ROOT.glob("client/**/*.py")]:
        rel = path.relative_to(ROOT).as_posix()
        if rel == "client/contract.py":
            continue
        text = path.read_text(encoding="utf-8")
        for name, pattern in patterns.items():
            if pattern.search(text):
                found[name].add(rel)
    dtypes = found.pop("audio dtypes")
    assert all(not files for files in found.values()), found
    assert dtypes <= dtype_copies, dtypes
