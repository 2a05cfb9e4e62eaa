"""The policy server against a real uvicorn on 127.0.0.1 with real HTTP and WebSocket clients.

The bundle is P's real PolicyNet (tiny config, random weights) exported by ht_service.export, so
"served == torch" compares the whole chain: JPEG decode + preprocessing, the Rust frontend, the
three ONNX graphs and the de-normalisation, against the torch model on the same observation.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

torch = pytest.importorskip("torch")
websockets = pytest.importorskip("websockets")

from hostile_tools import hello  # noqa: E402
from live_service import free_port  # noqa: E402
from server_helpers import (  # noqa: E402
    episode_messages,
    make_tiny_bundle,
    serve_in_thread,
    wait_ready,
)

from ht_service import wire  # noqa: E402
from ht_service.episodes import EpisodeReader  # noqa: E402
from ht_service.frontend import FrontendConfig, StreamingFrontend, spectrogram  # noqa: E402
from ht_service.imaging import ImageSpec, preprocess  # noqa: E402
from ht_service.runtime import select_frame_indices  # noqa: E402
from ht_service.server.app import create_app  # noqa: E402
from ht_service.server.settings import Settings  # noqa: E402
from ht_service.synthetic import write_synthetic_dataset  # noqa: E402

TOKEN = "s3cret-token-for-tests"
MSGPACK = {"content-type": "application/msgpack"}


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 2, seed=3)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory, episodes: list[Path]):
    return make_tiny_bundle(tmp_path_factory.mktemp("b") / "bundle", episodes[:1], seed=1)


@pytest.fixture(scope="module")
def server(bundle):
    app = create_app(Settings(bundle=bundle[3], max_message_bytes=1 << 20))
    with serve_in_thread(app) as url:
        wait_ready(url)
        yield url


def _observation(reader: EpisodeReader, step: int):
    t_obs = float(reader.frame_times_s[reader.frame_index_at(reader.step_times_s[step])])
    idx = select_frame_indices(reader.frame_times_s, t_obs, [-45, -30, -15, 0], 30.0)
    end = reader.sample_at_time(t_obs)
    return t_obs, idx, end


def _torch_actions(bundle, reader: EpisodeReader, idx: list[int], end: int) -> np.ndarray:
    net, _cfg, norm, path = bundle
    manifest = json.loads((path / "manifest.json").read_text())
    fc = FrontendConfig.from_dict(manifest["frontend"])
    spec_img = ImageSpec.from_dict(manifest["image"])
    images = np.stack([preprocess(reader.frame(i), spec_img) for i in idx])[None]
    spec = spectrogram(reader.audio[:end], reader.meta["audio_rate_hz"], fc)[None]
    with torch.no_grad():
        out = net(torch.from_numpy(images), torch.from_numpy(spec)).numpy()[0]
    return out * norm.action_std + norm.action_mean


def _ws_url(url: str) -> str:
    return url.replace("http://", "ws://") + "/v1/stream"


def _hello(**kw) -> bytes:
    return wire.pack(hello(**kw))


async def _expect_close(ws) -> tuple[int, str]:
    try:
        while True:
            await asyncio.wait_for(ws.recv(), 10)
    except websockets.ConnectionClosed as exc:
        assert exc.rcvd is not None
        return exc.rcvd.code, exc.rcvd.reason


def test_health_ready_model(server, bundle):
    assert httpx.get(server + "/healthz").json() == {"status": "ok"}
    ready = httpx.get(server + "/readyz").json()
    assert ready["ready"] is True and ready["default_bundle"] is False
    model = httpx.get(server + "/v1/model").json()
    assert model["horizon"] == 8 and model["frame_offsets"] == [-45, -30, -15, 0]
    assert model["serving"]["default_bundle"] is False
    assert model["serving"]["bundle_id"] == ready["bundle_id"]
    compute = model["serving"]["compute"]
    assert compute["keep_warm"] == "sessions" and compute["infer_workers"] >= 1
    assert compute["ort_threads"] >= 1
    assert model["frontend"]["norm_mean"] is not None  # the training normalisation travels


def test_streamed_equals_act_equals_torch(server, bundle, episodes):
    reader = EpisodeReader(episodes[0])
    t_obs, idx, end = _observation(reader, 50)
    ref = _torch_actions(bundle, reader, idx, end)

    body = {
        "audio": reader.audio[:end],
        "audio_rate_hz": reader.meta["audio_rate_hz"],
        "frames": [reader.jpeg(i) for i in idx],
        "observation_time": t_obs,
        "request_id": "r-1",
    }
    r = httpx.post(server + "/v1/act", content=wire.pack(body), headers=MSGPACK)
    assert r.status_code == 200, r.text
    single = wire.unpack(r.content)
    assert single["request_id"] == "r-1" and single["observation_time"] == t_obs
    assert single["actions"].shape == (8, 6) and single["actions"].dtype == np.float32
    assert set(single["timings"]) >= {"queue_ms", "compute_ms", "total_ms", "vision_ms"}
    np.testing.assert_allclose(single["actions"], ref, atol=1e-5, rtol=0)
    assert np.abs(ref).max() > 1e-4  # not a trivially zero output

    # the same observation as JSON over multipart (raw PCM + JPEG parts)
    files = {
        "meta": (
            None,
            json.dumps({"audio_rate_hz": 32000, "audio_channels": 4, "audio_dtype": "int16"}),
        ),
        "audio": ("a.pcm", reader.audio[:end].tobytes(), "application/octet-stream"),
    }
    for k, i in enumerate(idx):
        files[f"frame{k}"] = (f"f{k}.jpg", reader.jpeg(i), "image/jpeg")
    r = httpx.post(server + "/v1/act", files=files)
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(np.asarray(r.json()["actions"]), ref, atol=1e-5, rtol=0)

    async def stream() -> dict:
        async with websockets.connect(_ws_url(server)) as ws:
            await ws.send(_hello(robot_id="test-robot"))
            welcome = wire.unpack(await ws.recv())
            assert welcome["type"] == "welcome" and welcome["horizon"] == 8
            for msg in episode_messages(reader, t_obs):
                await ws.send(wire.pack(msg))
            await ws.send(wire.pack({"type": "act", "request_id": 41, "observation_time": t_obs}))
            chunk = wire.unpack(await asyncio.wait_for(ws.recv(), 20))
            # a second request at the same time: every frame now comes from the cache
            await ws.send(wire.pack({"type": "act", "request_id": 42, "observation_time": t_obs}))
            again = wire.unpack(await asyncio.wait_for(ws.recv(), 20))
            await ws.send(wire.pack({"type": "bye"}))
            code, _ = await _expect_close(ws)
            assert code == 1000
            return {"chunk": chunk, "again": again}

    res = asyncio.run(stream())
    chunk = res["chunk"]
    assert chunk["type"] == "chunk", chunk
    assert chunk["request_id"] == 41 and chunk["observation_time"] == t_obs
    assert chunk["frame_times"] == [float(reader.frame_times_s[i]) for i in idx]
    assert chunk["audio_end_sample"] == reader.first_sample_counter + end
    np.testing.assert_allclose(chunk["actions"], single["actions"], atol=1e-6, rtol=0)
    again = res["again"]
    assert again["timings"]["frames_cached"] == 4 and again["timings"]["frames_encoded"] == 0
    np.testing.assert_allclose(again["actions"], chunk["actions"], atol=1e-6, rtol=0)


def _clean_episode(folder: Path, mic_latency_s: float) -> Path:
    # no timestamp jitter: the server's online clock fit then equals the file's fit exactly, so
    # the window ends can be compared sample for sample
    return write_synthetic_dataset(
        folder, 1, seed=11, mic_latency_s=mic_latency_s, timing_jitter_s=0.0
    )[0]


@pytest.fixture(scope="module")
def latency_episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An episode whose audio lags the camera by 40 ms (the client's calibrated mic latency)."""
    return _clean_episode(tmp_path_factory.mktemp("lat"), 0.04)


@pytest.fixture(scope="module")
def clean_episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _clean_episode(tmp_path_factory.mktemp("clean"), 0.0)


def _training_sample(reader: EpisodeReader, step: int) -> tuple[float, list[int], int]:
    """The observation training builds for ``step`` (ht_service.policy.dataset): its time, the
    frames at the offsets and the audio window's end row (frame time + mic latency)."""
    from ht_service.policy.dataset import audio_window_ends, frame_indices_for_steps

    t = reader.step_times_s[step : step + 1]
    cur, idx = frame_indices_for_steps(reader.frame_times_s, t, [-45, -30, -15, 0], 30.0)
    end = int(audio_window_ends(reader, cur)[0])
    return float(t[0]), [int(i) for i in idx[0]], end


@pytest.mark.parametrize("which", ["extra_audio", "mic_latency"])
def test_stream_and_act_end_the_audio_window_where_training_does(
    server, bundle, clean_episode, latency_episode, which
):
    """Audio received after the frame (queueing, a late act) must not move the window's end,
    and the mic latency must: stream, /v1/act and training agree on the window."""
    path = clean_episode if which == "extra_audio" else latency_episode
    reader = EpisodeReader(path)
    lat = float(reader.meta["mic_latency_s"])
    assert lat == (0.0 if which == "extra_audio" else 0.04)
    first = reader.first_sample_counter
    steps = [30, 41, 52]
    samples = [_training_sample(reader, s) for s in steps]
    refs = [_torch_actions(bundle, reader, idx, end) for _, idx, end in samples]
    t_last = samples[-1][0]

    async def stream() -> list[dict]:
        async with websockets.connect(_ws_url(server)) as ws:
            await ws.send(_hello(mic_latency_s=lat))
            welcome = wire.unpack(await ws.recv())
            assert welcome["camera_rate_hz"] == 30.0 and welcome["mic_latency_s"] == lat
            # everything up to 0.25 s past the last observation has arrived before the acts
            for msg in episode_messages(reader, t_last + 0.25):
                await ws.send(wire.pack(msg))
            out = []
            for k, (t, _, _) in enumerate(samples):
                await ws.send(wire.pack({"type": "act", "request_id": k, "observation_time": t}))
                out.append(wire.unpack(await asyncio.wait_for(ws.recv(), 20)))
            await ws.send(wire.pack({"type": "bye"}))
            await _expect_close(ws)
            return out

    chunks = asyncio.run(stream())
    newest = first + reader.sample_at_time(t_last + 0.25)
    for chunk, (_t, idx, end), ref in zip(chunks, samples, refs, strict=True):
        assert chunk["type"] == "chunk", chunk
        assert chunk["frame_times"] == [float(reader.frame_times_s[i]) for i in idx]
        assert chunk["audio_end_sample"] == chunk["audio_wanted_end_sample"] == first + end
        assert newest - chunk["audio_end_sample"] > 6000  # newer audio was there, and unused
        t_end = reader.time_of_sample(end)
        assert chunk["audio_end_time"] == pytest.approx(t_end, abs=1e-6)
        np.testing.assert_allclose(chunk["actions"], ref, atol=1e-4, rtol=0)

    # /v1/act: the audio up to the frame's capture time + mic latency, or a longer buffer cut
    # there with audio_end_sample
    t, idx, end = samples[1]
    extra = reader.sample_at_time(t + 0.3)
    for audio, cut in ((reader.audio[:end], None), (reader.audio[:extra], end)):
        body = {"audio": audio, "audio_rate_hz": 32000, "frames": [reader.jpeg(i) for i in idx]}
        if cut is not None:
            body["audio_end_sample"] = cut
        r = httpx.post(server + "/v1/act", content=wire.pack(body), headers=MSGPACK)
        assert r.status_code == 200, r.text
        reply = wire.unpack(r.content)
        assert reply["audio_end_sample"] == end
        np.testing.assert_allclose(reply["actions"], refs[1], atol=1e-4, rtol=0)
    # the windows differ (the tiny random model hardly reacts to audio, so the actions alone
    # would not tell a wrong window apart)
    fc = FrontendConfig.from_dict(json.loads((bundle[3] / "manifest.json").read_text())["frontend"])
    right = spectrogram(reader.audio[:end], 32000, fc)
    assert np.abs(spectrogram(reader.audio[:extra], 32000, fc) - right).max() > 1.0
    body["audio_end_sample"] = extra + 1
    r = httpx.post(server + "/v1/act", content=wire.pack(body), headers=MSGPACK)
    assert r.status_code == 422 and "audio_end_sample" in r.text


def test_stream_waits_briefly_for_the_latency_audio_then_clamps(server, bundle, latency_episode):
    """An act sent right after its frame: the window's audio (frame time + latency) is still on
    its way; the server waits for it (bounded), and past the deadline clamps and says so."""
    reader = EpisodeReader(latency_episode)
    first = reader.first_sample_counter
    t, idx, end = _training_sample(reader, 45)
    ref = _torch_actions(bundle, reader, idx, end)
    t_frame = float(reader.frame_times_s[idx[-1]])
    # the recorded blocks up to the current frame go before the act (they end less than one
    # block, 33 ms, past the frame: short of the 40 ms latency); the blocks after it follow it
    every = episode_messages(reader, t_frame + 0.2)
    k = next(
        i
        for i, m in enumerate(every)
        if m["type"] == "frame" and m["capture_time"] == pytest.approx(t_frame, abs=1e-9)
    )
    msgs, later = every[: k + 1], [m for m in every[k + 1 :] if m["type"] == "audio"]
    sent = msgs[k - 1] if msgs[k - 1]["type"] == "audio" else msgs[k - 2]
    sent_end = sent["first_sample_index"] + len(sent["pcm"]) // 8
    assert sent_end < first + end  # the window's audio is really still missing at the act

    async def stream() -> tuple[dict, dict]:
        async with websockets.connect(_ws_url(server)) as ws:
            await ws.send(_hello(mic_latency_s=0.04))
            await ws.recv()
            for msg in msgs:
                await ws.send(wire.pack(msg))
            await ws.send(wire.pack({"type": "act", "request_id": 1, "observation_time": t}))
            # the rest follows a moment later (well inside the server's wait): sent at once, the
            # server could read it before its chunk task even starts, and then need no wait
            await asyncio.sleep(0.05)
            for msg in later:  # arrives within the wait
                await ws.send(wire.pack(msg))
            waited = wire.unpack(await asyncio.wait_for(ws.recv(), 20))
            t_future = t + 5.0  # a frame time whose audio never comes
            await ws.send(
                wire.pack(
                    {
                        "type": "frame",
                        "capture_time": t_future,
                        "jpeg": reader.jpeg(idx[-1]),
                    }
                )
            )
            await ws.send(wire.pack({"type": "act", "request_id": 2, "observation_time": t_future}))
            clamped = wire.unpack(await asyncio.wait_for(ws.recv(), 20))
            await ws.send(wire.pack({"type": "bye"}))
            await _expect_close(ws)
            return waited, clamped

    waited, clamped = asyncio.run(stream())
    assert waited["type"] == "chunk", waited
    assert waited["audio_end_sample"] == waited["audio_wanted_end_sample"] == first + end
    # no gap: the same share of real signal as the contiguous recording (it starts 2 s back)
    fc = FrontendConfig.from_dict(json.loads((bundle[3] / "manifest.json").read_text())["frontend"])
    ref_st = StreamingFrontend(fc, 4, 32000, dtype=reader.meta["audio_dtype"])
    ref_st.push(np.ascontiguousarray(reader.audio[:end]), first_sample_index=first)
    assert waited["audio_real_fraction"] == pytest.approx(ref_st.window().real_fraction, abs=1e-9)
    assert waited["timings"]["audio_wait_ms"] > 0.0
    np.testing.assert_allclose(waited["actions"], ref, atol=1e-4, rtol=0)
    assert clamped["type"] == "chunk", clamped
    newest = int(later[-1]["first_sample_index"]) + len(later[-1]["pcm"]) // 8
    assert clamped["audio_end_sample"] == newest
    assert clamped["audio_wanted_end_sample"] > newest + 32000 * 4
    assert clamped["timings"]["audio_wait_ms"] >= 100.0  # waited for HT_AUDIO_WAIT_S (0.15 s)
    # Honest when audio stops: the 5 s the window should cover and never received count as
    # missing, so the window (clamped to old audio) reads as no real audio at all.
    assert waited["audio_real_fraction"] > 0.9 and waited["audio_gap_fraction"] == 0.0
    assert clamped["audio_real_fraction"] == 0.0 and clamped["audio_gap_fraction"] == 1.0


def test_tick_mode_chunks_follow_the_audio_clock(server, episodes):
    reader = EpisodeReader(episodes[1])
    t_end = float(reader.step_times_s[40])

    async def run() -> list[dict]:
        chunks = []
        async with websockets.connect(_ws_url(server)) as ws:
            await ws.send(_hello(mode="tick", h=2))
            assert wire.unpack(await ws.recv())["h"] == 2
            for msg in episode_messages(reader, t_end):
                await ws.send(wire.pack(msg))
                await asyncio.sleep(0.002)  # a live-ish pace, lets chunks come back
            await ws.send(wire.pack({"type": "bye"}))
            try:
                while True:
                    m = wire.unpack(await asyncio.wait_for(ws.recv(), 10))
                    if m["type"] == "chunk":
                        chunks.append(m)
            except websockets.ConnectionClosed:
                pass
        return chunks

    chunks = asyncio.run(run())
    assert len(chunks) >= 5
    ticks = [c["tick"] for c in chunks]
    assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)
    t0 = chunks[0]["observation_time"] - chunks[0]["tick"] * 2 / 30.0
    for c in chunks:
        assert c["request_id"] is None
        assert c["observation_time"] == pytest.approx(t0 + c["tick"] * 2 / 30.0, abs=1e-9)
        assert c["actions"].shape == (8, 6)
    # skipped ticks are accounted for: every tick up to the last is either sent or counted
    last = chunks[-1]["tick"]
    assert len(chunks) + sum(c["skipped_ticks"] for c in chunks) >= last - chunks[0]["tick"]


def test_bad_messages_are_refused_and_the_server_keeps_serving(server):
    async def one(messages: list, hello: bytes | None = None) -> tuple[int, str]:
        async with websockets.connect(_ws_url(server), max_size=None) as ws:
            await ws.send(hello if hello is not None else _hello())
            if hello is None or b"welcome" not in hello:
                first = await asyncio.wait_for(ws.recv(), 10) if hello is None else None
                if first is not None:
                    assert wire.unpack(first)["type"] == "welcome"
            for m in messages:
                await ws.send(m)
            return await _expect_close(ws)

    async def run() -> dict:
        out = {}
        out["text"] = await one(["not binary"])
        out["garbage"] = await one([b"\xc1\xc1\xc1"])
        out["unknown"] = await one([wire.pack({"type": "launch_missiles"})])
        out["bad_dtype"] = await one(
            [wire.pack({"type": "audio", "first_sample_index": 0, "capture_time": 0.0,
                        "samples": {"__nd__": ["object", [2, 4], b"x" * 8]}})]
        )  # fmt: skip
        out["pcm_size"] = await one(
            [wire.pack({"type": "audio", "first_sample_index": 0, "capture_time": 0.0,
                        "pcm": b"\x00" * 7})]
        )  # fmt: skip
        out["backwards"] = await one(
            [
                wire.pack({"type": "audio", "first_sample_index": 1000, "capture_time": 0.0,
                           "pcm": b"\x00" * 800}),
                wire.pack({"type": "audio", "first_sample_index": 10, "capture_time": 0.1,
                           "pcm": b"\x00" * 800}),
            ]
        )  # fmt: skip
        out["bad_jpeg"] = await one(
            [wire.pack({"type": "frame", "capture_time": 0.0, "jpeg": b"\xff\xd8garbage"})]
        )
        out["oversized"] = await one([b"\x00" * ((1 << 20) + 10)])
        out["second_hello"] = await one([_hello()])
        out["bad_hello"] = await one([], hello=_hello(audio_rate_hz=5))
        out["hello_not_first"] = await one([], hello=wire.pack({"type": "act"}))
        return out

    res = asyncio.run(run())
    assert res["text"][0] == 1003
    assert res["garbage"][0] == 4400 and "msgpack" in res["garbage"][1]
    assert res["unknown"][0] == 4400 and "launch_missiles" in res["unknown"][1]
    assert res["bad_dtype"][0] == 4400 and "object" in res["bad_dtype"][1]
    assert res["pcm_size"][0] == 4400 and "multiple" in res["pcm_size"][1]
    assert res["backwards"][0] == 4400 and "backwards" in res["backwards"][1]
    assert res["bad_jpeg"][0] == 4400 and "image" in res["bad_jpeg"][1]
    assert res["oversized"][0] == 1009
    assert res["second_hello"][0] == 4409
    assert res["bad_hello"][0] == 4422 and "audio_rate_hz" in res["bad_hello"][1]
    assert res["hello_not_first"][0] == 4409

    # HTTP: JSON errors naming the problem, never a traceback
    r = httpx.post(server + "/v1/act", content=b"\x00" * ((1 << 20) + 1), headers=MSGPACK)
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"
    r = httpx.post(server + "/v1/act", content=b"\xc1", headers=MSGPACK)
    assert r.status_code == 400 and r.json()["error"]["code"] == "bad_msgpack"
    r = httpx.post(server + "/v1/act", content=b"{}", headers={"content-type": "text/plain"})
    assert r.status_code == 415
    body = wire.pack({"audio_rate_hz": 32000, "audio": np.zeros((100, 4), np.int16), "frames": []})
    r = httpx.post(server + "/v1/act", content=body, headers=MSGPACK)
    assert r.status_code == 422 and r.json()["error"]["field"] == "frames"
    assert "Traceback" not in r.text
    import msgpack  # a hand-made message with a dtype our own packer refuses to write

    body = msgpack.packb(
        {"audio_rate_hz": 32000, "audio": {"__nd__": ["complex64", [100, 4], b"\0" * 3200]}}
    )
    r = httpx.post(server + "/v1/act", content=body, headers=MSGPACK)
    assert r.status_code == 400 and "complex" in r.json()["error"]["message"]
    r = httpx.get(server + "/v1/nothing")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"

    # still serving
    assert httpx.get(server + "/healthz").status_code == 200
    assert httpx.get(server + "/readyz").status_code == 200
    metrics = httpx.get(server + "/metrics").text
    assert 'ht_errors_total{kind="ws_close_4400"}' in metrics
    assert "ht_compute_seconds_bucket" in metrics and "ht_sessions" in metrics


def test_token_is_enforced(bundle):
    app = create_app(Settings(bundle=bundle[3], token=TOKEN))
    with serve_in_thread(app) as url:
        wait_ready(url, token=TOKEN)
        assert httpx.get(url + "/healthz").status_code == 200  # liveness stays open
        for path in ("/readyz", "/metrics", "/v1/model"):
            r = httpx.get(url + path)
            assert r.status_code == 401, path
            assert r.json()["error"]["code"] == "unauthorized"
            assert r.headers["www-authenticate"] == "Bearer"
            bad = httpx.get(url + path, headers={"Authorization": "Bearer wrong-token-xx"})
            assert bad.status_code == 401
            ok = httpx.get(url + path, headers={"Authorization": f"Bearer {TOKEN}"})
            assert ok.status_code == 200, path
        assert httpx.post(url + "/v1/act", content=b"", headers=MSGPACK).status_code == 401

        async def ws_cases() -> dict:
            out = {}
            async with websockets.connect(_ws_url(url)) as ws:
                await ws.send(_hello())
                out["none"] = await _expect_close(ws)
            async with websockets.connect(
                _ws_url(url), additional_headers={"Authorization": "Bearer nope-nope-nope"}
            ) as ws:
                out["bad_header"] = await _expect_close(ws)
            async with websockets.connect(_ws_url(url)) as ws:
                await ws.send(_hello(token=TOKEN))
                out["hello_token"] = wire.unpack(await ws.recv())["type"]
            async with websockets.connect(
                _ws_url(url), additional_headers={"Authorization": f"Bearer {TOKEN}"}
            ) as ws:
                await ws.send(_hello())
                out["header_token"] = wire.unpack(await ws.recv())["type"]
            return out

        res = asyncio.run(ws_cases())
        assert res["none"][0] == 4401 and res["bad_header"][0] == 4401
        assert res["hello_token"] == "welcome" and res["header_token"] == "welcome"


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_non_loopback_bind_without_token_is_refused(bundle):
    from ht_service.server.app import ServiceState

    state = ServiceState(Settings(bundle=bundle[3], host="0.0.0.0"))
    with pytest.raises(RuntimeError, match="without a token"):
        state.check_bind()
    ServiceState(Settings(bundle=bundle[3], host="0.0.0.0", token=TOKEN)).check_bind()
    ServiceState(Settings(bundle=bundle[3], host="0.0.0.0", allow_remote=True)).check_bind()
    ServiceState(Settings(bundle=bundle[3], host="127.0.0.1")).check_bind()
    # second line of defence: a request that arrived over a non-loopback connection is refused
    remote = {"server": ("10.0.0.5", 8000), "client": ("10.0.0.7", 40000)}
    local = {"server": ("127.0.0.1", 8000), "client": ("127.0.0.1", 40000)}
    open_state = ServiceState(Settings(bundle=bundle[3]))
    assert open_state._remote_without_token(remote) is True
    assert open_state._remote_without_token(local) is False
    assert (
        ServiceState(Settings(bundle=bundle[3], token=TOKEN))._remote_without_token(remote) is False
    )
    allow = ServiceState(Settings(bundle=bundle[3], allow_remote=True))
    assert allow._remote_without_token(remote) is False
    # and the app refuses to start under uvicorn with such a bind, or with a bad HT_BUNDLE
    app = create_app(Settings(bundle=bundle[3], host="0.0.0.0"))
    with pytest.raises(RuntimeError), serve_in_thread(app, timeout_s=10):
        pass
    app = create_app(Settings(bundle=bundle[3].parent / "no-such-bundle"))
    with pytest.raises(RuntimeError), serve_in_thread(app, timeout_s=10):
        pass


def test_slow_model_does_not_block_liveness(bundle, episodes):
    app = create_app(
        Settings(bundle=bundle[3], debug_infer_delay_s=1.0, max_sessions=1, hello_timeout_s=0.5)
    )
    reader = EpisodeReader(episodes[0])
    t_obs, idx, end = _observation(reader, 30)
    body = wire.pack(
        {"audio": reader.audio[:end], "audio_rate_hz": 32000,
         "frames": [reader.jpeg(i) for i in idx]}
    )  # fmt: skip
    with serve_in_thread(app) as url:
        wait_ready(url, timeout_s=30)

        async def run() -> tuple[float, list[float], int]:
            async with httpx.AsyncClient(base_url=url, timeout=30) as client:
                t0 = time.perf_counter()
                act = asyncio.ensure_future(client.post("/v1/act", content=body, headers=MSGPACK))
                await asyncio.sleep(0.2)  # the act is now sleeping inside the worker
                lat = []
                for _ in range(5):
                    t = time.perf_counter()
                    r = await client.get("/healthz")
                    assert r.status_code == 200
                    lat.append(time.perf_counter() - t)
                resp = await act
                return time.perf_counter() - t0, lat, resp.status_code

        total, lat, status = asyncio.run(run())
        assert status == 200
        assert total >= 1.0  # the act really was slow
        assert max(lat) < 0.5, lat  # liveness answered while it ran

        async def session() -> list[dict]:
            got = []
            async with websockets.connect(_ws_url(url)) as ws:
                await ws.send(_hello())
                wire.unpack(await ws.recv())
                await ws.send(wire.pack({"type": "act", "request_id": 0}))
                got.append(wire.unpack(await ws.recv()))  # no frames yet: an error, not a close
                await ws.send(wire.pack({"type": "ping", "t": 1.25}))
                got.append(wire.unpack(await ws.recv()))
                for msg in episode_messages(reader, t_obs):
                    await ws.send(wire.pack(msg))
                for rid in (1, 2, 3):  # 1 runs (slowly); 2 waits and is replaced by 3
                    await ws.send(wire.pack({"type": "act", "request_id": rid}))
                async with websockets.connect(_ws_url(url)) as second:  # over HT_MAX_SESSIONS
                    await second.send(_hello())  # a session only counts once it said hello
                    got.append({"second": await _expect_close(second)})
                while len(got) < 6:
                    got.append(wire.unpack(await asyncio.wait_for(ws.recv(), 20)))
            async with websockets.connect(_ws_url(url)) as silent:  # no hello in 0.5 s
                got.append({"silent": await _expect_close(silent)})
            return got

        got = asyncio.run(session())
        assert got.pop(2)["second"][0] == 1013
        assert got.pop()["silent"] == (4408, "no hello message in time")
        assert got[0]["type"] == "error" and got[0]["code"] == "no_frames"
        assert got[1] == {"type": "pong", "t": 1.25, "server_time": got[1]["server_time"]}
        replies = {(m["type"], m["request_id"]) for m in got[2:]}
        assert replies == {("chunk", 1), ("error", 2), ("chunk", 3)}
        assert next(m for m in got[2:] if m["type"] == "error")["code"] == "superseded"


def test_serves_default_bundle_without_configuration(monkeypatch):
    from ht_service.bundle import DEFAULT_BUNDLE_DIR

    if not (DEFAULT_BUNDLE_DIR / "manifest.json").is_file():
        pytest.skip("default bundle not built yet (ht bundle build-default)")
    monkeypatch.delenv("HT_BUNDLE", raising=False)
    app = create_app(Settings())
    with serve_in_thread(app) as url:
        ready = wait_ready(url)
        assert ready["default_bundle"] is True
        model = httpx.get(url + "/v1/model").json()
        assert model["serving"]["default_bundle"] is True
        assert "default" in model["serving"]["default_bundle_note"]
        assert model["training"]["default_bundle"] is True


def test_uvicorn_command_line(bundle, tmp_path):
    """`uvicorn ht_service:app` itself (the README's first command), and its bind refusal."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith(("HT_", "UVICORN_"))}
    env["HT_BUNDLE"] = str(bundle[3])
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "ht_service:app", "--port", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        ready = wait_ready(f"http://127.0.0.1:{port}", timeout_s=60)
        assert ready["ready"] is True and ready["default_bundle"] is False
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    # beyond loopback without a token: uvicorn exits at startup with the reason in its log
    out = subprocess.run(
        [sys.executable, "-m", "uvicorn", "ht_service:app", "--host", "0.0.0.0", "--port",
         str(free_port())],
        env=env, capture_output=True, timeout=60,
    )  # fmt: skip
    assert out.returncode != 0
    assert b"without a token" in out.stdout + out.stderr


def test_settings_from_env_name_the_bad_variable(tmp_path):
    s = Settings.from_env(
        {"HT_BUNDLE": str(tmp_path), "HT_TOKEN": TOKEN, "HT_MAX_SESSIONS": "3",
         "HT_ALLOW_REMOTE": "1", "HT_ORT_THREADS": "2", "HT_DATA_ROOT": str(tmp_path)}
    )  # fmt: skip
    assert s.bundle == tmp_path and s.token == TOKEN and s.max_sessions == 3
    assert s.allow_remote is True and s.ort_threads == 2 and s.data_root == tmp_path
    assert "token" not in s.public() and s.public()["token_configured"] is True
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    assert Settings.from_env({"HT_TOKEN_FILE": str(token_file)}).token == TOKEN
    for env, name in [
        ({"HT_MAX_SESSIONS": "many"}, "HT_MAX_SESSIONS"),
        ({"HT_MAX_SESSIONS": "0"}, "HT_MAX_SESSIONS"),
        ({"HT_ALLOW_REMOTE": "maybe"}, "HT_ALLOW_REMOTE"),
        ({"HT_TOKEN": "short"}, "HT_TOKEN"),
        ({"HT_SESSION_IDLE_S": "-1"}, "HT_SESSION_IDLE_S"),
    ]:
        with pytest.raises(ValueError, match=name):
            Settings.from_env(env)


def test_vision_only_bundle_serves_without_audio(tmp_path, episodes):
    net, cfg, norm, path = make_tiny_bundle(tmp_path / "vo", episodes[:1], variant="vision_only")
    reader = EpisodeReader(episodes[0])
    t_obs, idx, _ = _observation(reader, 50)
    images = np.stack([preprocess(reader.frame(i), cfg.image) for i in idx])[None]
    with torch.no_grad():
        ref = net(torch.from_numpy(images)).numpy()[0] * norm.action_std + norm.action_mean
    with serve_in_thread(create_app(Settings(bundle=path))) as url:
        wait_ready(url)
        body = wire.pack({"audio_rate_hz": 32000, "frames": [reader.jpeg(i) for i in idx]})
        r = httpx.post(url + "/v1/act", content=body, headers=MSGPACK)
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(wire.unpack(r.content)["actions"], ref, atol=1e-5)

        async def run() -> list[dict]:
            async with websockets.connect(_ws_url(url)) as ws:
                await ws.send(_hello(mode="tick"))
                assert wire.unpack(await ws.recv())["uses_audio"] is False
                frames = [m for m in episode_messages(reader, t_obs) if m["type"] == "frame"]
                for m in frames:
                    await ws.send(wire.pack(m))
                    await asyncio.sleep(0.002)
                await ws.send(wire.pack({"type": "bye"}))
                out = []
                with contextlib.suppress(websockets.ConnectionClosed):
                    while True:
                        out.append(wire.unpack(await asyncio.wait_for(ws.recv(), 10)))
                return out

        chunks = [m for m in asyncio.run(run()) if m["type"] == "chunk"]
        assert len(chunks) >= 3 and all(c["audio_end_sample"] is None for c in chunks)


def test_malformed_fields_close_with_a_reason_never_an_internal_error(server):
    audio = {"type": "audio", "first_sample_index": 0, "capture_time": 0.0}
    cases = [
        dict(audio),  # neither pcm nor samples
        dict(audio, pcm=b"\0" * 8, samples=np.zeros((1, 4), np.int16)),
        dict(audio, first_sample_index="zero", pcm=b"\0" * 8),
        dict(audio, first_sample_index=-5, pcm=b"\0" * 8),
        dict(audio, capture_time=float("nan"), pcm=b"\0" * 8),
        dict(audio, samples=np.zeros((4, 3), np.int16)),  # 3 channels, hello said 4
        dict(audio, samples=np.zeros((4, 4), np.float32)),  # dtype differs from the hello
        dict(audio, pcm=b"\0" * 8 * 40000),  # over 1 s in one block
        {"type": "frame", "capture_time": 0.0, "image": np.zeros((4, 4), np.uint8)},
        {"type": "frame", "capture_time": 0.0, "image": np.zeros((4, 4, 3), np.float32)},
        {"type": "frame", "capture_time": 0.0},
        {"type": "act", "request_id": {"nested": 1}},
        {"type": "act", "request_id": "x" * 500},
        {"type": "act", "observation_time": "now"},
        {"type": 7},
        [1, 2, 3],
    ]

    async def run() -> list[tuple[int, str]]:
        out = []
        for msg in cases:
            async with websockets.connect(_ws_url(server)) as ws:
                await ws.send(_hello())
                assert wire.unpack(await ws.recv())["type"] == "welcome"
                await ws.send(wire.pack(msg))
                out.append(await _expect_close(ws))
        return out

    closes = asyncio.run(run())
    for msg, (code, reason) in zip(cases, closes, strict=True):
        assert code in (4400, 4422), (msg, code, reason)
        assert reason and "Traceback" not in reason
    assert httpx.get(server + "/healthz").status_code == 200


def test_act_bad_fields_get_4xx_json_naming_the_field(server, episodes):
    reader = EpisodeReader(episodes[0])
    jpegs = [reader.jpeg(i) for i in range(4)]
    ok = {"audio": np.zeros((3200, 4), np.int16), "audio_rate_hz": 32000, "frames": jpegs}
    cases = {
        "audio_rate_hz": dict(ok, audio_rate_hz=5),
        "audio": dict(ok, audio=np.zeros((3200, 4, 2), np.int16)),
        "pcm": dict({k: v for k, v in ok.items() if k != "audio"}, pcm=b"\0" * 7,
                    audio_channels=4, audio_dtype="int16"),
        "audio_dtype": dict({k: v for k, v in ok.items() if k != "audio"}, pcm=b"\0" * 8,
                            audio_channels=4, audio_dtype="float64"),
        "frames[2]": dict(ok, frames=[*jpegs[:2], b"nope", jpegs[3]]),
        "frames[0]": dict(ok, frames=[np.zeros((8, 8), np.uint8), *jpegs[1:]]),
        "channel_mask": dict(ok, channel_mask=[True, False]),
        "request_id": dict(ok, request_id=[1]),
        "observation_time": dict(ok, observation_time="soon"),
    }  # fmt: skip
    for field, body in cases.items():
        r = httpx.post(server + "/v1/act", content=wire.pack(body), headers=MSGPACK)
        assert 400 <= r.status_code < 500, (field, r.status_code, r.text)
        err = r.json()["error"]
        assert field.split("[")[0] in (err.get("field") or "") + err["message"], (field, err)
    r = httpx.post(server + "/v1/act", content=wire.pack(ok), headers=MSGPACK)
    assert r.status_code == 200


def _gauge(url: str, name: str) -> float:
    for line in httpx.get(url + "/metrics").text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"{name} not in /metrics")


@pytest.mark.parametrize("mode", ["sessions", "off"])
def test_keep_warm_spins_only_while_a_session_is_open(bundle, mode):
    import os

    app = create_app(Settings(bundle=bundle[3], keep_warm=mode))
    warm = app.state.ht.keep_warm
    expected = max(1, os.cpu_count() or 1) if mode == "sessions" else 0
    with serve_in_thread(app) as url:
        wait_ready(url)
        assert _gauge(url, "ht_keep_warm_threads") == 0.0

        async def session() -> tuple[float, int, int]:
            async with websockets.connect(_ws_url(url)) as ws:
                await ws.send(_hello())
                assert wire.unpack(await ws.recv())["type"] == "welcome"
                first = warm.rounds
                await asyncio.sleep(0.2)
                return _gauge(url, "ht_keep_warm_threads"), first, warm.rounds

        threads, first, later = asyncio.run(session())
        assert threads == expected and warm.running in (0, expected)
        if mode == "sessions":
            assert later > first  # the spinners did work while the session was open
        deadline = time.monotonic() + 5
        while warm.running and time.monotonic() < deadline:
            time.sleep(0.02)
        assert warm.running == 0 and _gauge(url, "ht_keep_warm_threads") == 0.0


def test_keep_warm_counts_sessions_and_checks_its_setting():
    from ht_service.server.warm import KeepWarm

    warm = KeepWarm("sessions", threads=1)
    warm.acquire()
    warm.acquire()
    warm.release()
    assert warm.running == 1  # one session still open
    warm.release()
    assert warm.running == 0
    always = KeepWarm("always", threads=1)
    always.start()
    always.release()  # sessions do not turn "always" off
    assert always.running == 1
    always.shutdown()
    assert always.running == 0
    with pytest.raises(ValueError, match="HT_KEEP_WARM must be one of off, sessions, always"):
        Settings.from_env({"HT_KEEP_WARM": "turbo"})
    assert Settings.from_env({"HT_KEEP_WARM": "Always"}).keep_warm == "always"
    assert Settings.from_env({}).keep_warm == "sessions"
    with pytest.raises(ValueError, match="keep-warm mode"):
        KeepWarm("turbo")
