"""Cross-session batching and frame skipping (ht_service/server/batching.py, session.py).

Batching: a real uvicorn server on 127.0.0.1 with two real WebSocket clients streaming different
frames and audio; their chunks share encoder calls (the server's counters say so) and equal, to
float rounding, the chunks an unbatched server gives the same streams. Frame skipping: a
session (the committed default bundle, real ONNX Runtime) encodes exactly the frames its chunks
select, once each, and its chunks equal those of a session that encodes every frame.
"""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_helpers import serve_in_thread, wait_ready

from ht_service import wire
from ht_service.bundle import DEFAULT_BUNDLE_DIR
from ht_service.episodes import EpisodeReader
from ht_service.imaging import ImageLimits
from ht_service.runtime import BundlePolicy
from ht_service.server.app import create_app
from ht_service.server.session import Hello, StreamSession
from ht_service.server.settings import Settings
from ht_service.synthetic import write_synthetic_dataset

websockets = pytest.importorskip("websockets")

RATE = 32000
BLOCK = 1067  # samples per audio block, one control step at 30 Hz


@pytest.fixture(scope="module")
def reader(tmp_path_factory: pytest.TempPathFactory) -> EpisodeReader:
    return EpisodeReader(write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 1, seed=5)[0])


@pytest.fixture(scope="module")
def policy() -> BundlePolicy:
    return BundlePolicy(DEFAULT_BUNDLE_DIR, threads=1)


def _stream(reader: EpisodeReader, n_frames: int, seed: int) -> list[tuple]:
    """A robot's messages in capture order: 30 Hz frames (the episode's JPEGs, in an order the
    seed picks, capture times jittered by up to 0.5 ms) and 32 kHz int16 audio blocks."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(reader.n_frames)
    events = []
    for i in range(n_frames):
        t = 0.01 + i / 30 + float(rng.uniform(-5e-4, 5e-4))
        events.append((t, 0, "frame", reader.jpeg(int(order[i % len(order)]))))
    audio = reader.audio
    shift = int(rng.integers(0, audio.shape[0] - BLOCK))
    for k in range(int((n_frames / 30) * RATE / BLOCK)):
        row = (shift + k * BLOCK) % (audio.shape[0] - BLOCK)
        events.append(
            (k * BLOCK / RATE, 1, "audio", np.ascontiguousarray(audio[row : row + BLOCK]))
        )
    events.sort(key=lambda e: (e[0], e[1]))
    return events


def _run_session(policy, events, mode: str, h: int, frame_skip: bool, act_times=()):
    """Apply ``events`` to a session as the server does, with a background encoder that keeps
    up (every needed frame encoded as it arrives); ticks (tick mode) or acts at ``act_times``
    (request mode, each once its audio has arrived) are computed at once."""
    s = StreamSession(
        policy, Hello(4, RATE, "int16", 30.0, mode, h, None, None), ImageLimits(),
        frame_skip=frame_skip,
    )  # fmt: skip
    entries, chunks, acts = [], [], list(act_times)
    for t, _, kind, data in events:
        if kind == "frame":
            entries.append(s.add_frame(data, t))
            while s.has_unencoded():
                s.encode_pending(1)
            continue
        s.push_audio(data, round(t * RATE), t)
        due = s.due_tick()
        if due is not None:
            chunks.append(s.compute(due[1]))
        while acts and acts[0] <= s.default_observation_time():
            s.note_request(acts[0])
            chunks.append(s.compute(acts.pop(0)))
    return s, entries, chunks


def _check_only_selected_encoded(s, entries, chunks, early: int | None) -> set[float]:
    selected = {t for c in chunks for t in c.frame_times}
    encoded = {e.t for e in entries if e.emb is not None}
    assert selected <= encoded
    if early is not None:
        # a frame no chunk used was encoded only while the session had nothing to predict
        # from yet (the first chunk's frame lag): among the first few frames
        assert all(t <= entries[early].t for t in encoded - selected), sorted(encoded - selected)
    assert s.frames_encoded == len(encoded)  # each frame through the encoder once
    assert s.frames_encoded_in_chunks <= 1  # the background encoder predicted the rest
    stats = s.close()
    assert stats["frames_received"] == len(entries)
    assert stats["frames_skipped"] + stats["frames_encoded"] == len(entries)
    return encoded


def test_tick_mode_encodes_only_the_frames_ticks_select(policy, reader) -> None:
    # offsets -45, -30, -15, 0 frames, a tick every h = 3 steps at 30 Hz: every offset is a
    # multiple of 3 frames, so only every third frame can ever be selected
    events = _stream(reader, 120, seed=1)
    s, entries, chunks = _run_session(policy, events, "tick", 3, frame_skip=True)
    encoded = _check_only_selected_encoded(s, entries, chunks, early=3)
    assert len(chunks) >= 38
    assert len(encoded) <= 120 // 3 + 6  # every third, and a few at the offsets' boundaries
    assert s.stats()["encoder_passes_saved_fraction"] >= 0.6
    base, base_entries, base_chunks = _run_session(policy, events, "tick", 3, frame_skip=False)
    assert base.frames_encoded == len(base_entries) == 120  # without skipping: every frame
    assert len(base_chunks) == len(chunks)
    for a, b in zip(chunks, base_chunks, strict=True):
        assert a.frame_times == b.frame_times
        np.testing.assert_array_equal(a.actions, b.actions)


def test_request_mode_skips_frames_once_the_cadence_is_steady(policy, reader) -> None:
    events = _stream(reader, 120, seed=2)
    steady = [0.0567 + 0.1 * k for k in range(38)]  # an act every 3 steps
    s, entries, chunks = _run_session(policy, events, "request", 3, True, steady)
    assert len(chunks) == len(steady)
    # every frame until 3 acts set the cadence; later, both candidates where the frame lag
    # varied between acts (blocks and frames drift against each other here)
    encoded = _check_only_selected_encoded(s, entries, chunks, early=None)
    assert len(encoded) <= 120 // 3 + 12
    base, _, base_chunks = _run_session(policy, events, "request", 3, False, steady)
    assert base.frames_encoded == 120
    for a, b in zip(chunks, base_chunks, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
    # an irregular robot gets every frame encoded ahead (no cadence to predict)
    rng = np.random.default_rng(0)
    irregular = list(np.cumsum(rng.uniform(0.05, 0.15, 30)))
    s2, entries2, _ = _run_session(policy, events, "request", 3, True, irregular)
    assert s2.frames_encoded == len(entries2)


# -- two robots, one server ----------------------------------------------------------------


def _metric(text: str, name: str, **labels: str) -> float:
    lab = ",".join(f'{k}="{v}"' for k, v in labels.items())
    pat = re.escape(name) + (r"\{" + re.escape(lab) + r"\}" if lab else "") + r" ([0-9.e+-]+)"
    m = re.search(pat, text)
    return float(m.group(1)) if m else 0.0


async def _robot(url: str, events: list[tuple], acts: list[float], start: asyncio.Event):
    async with websockets.connect(url, max_size=None) as ws:
        await ws.send(
            wire.pack(
                {"type": "hello", "protocol": 1, "audio_channels": 4, "audio_rate_hz": RATE,
                 "audio_dtype": "int16", "camera_rate_hz": 30.0, "mode": "request", "h": 2}
            )
        )  # fmt: skip
        assert wire.unpack(await ws.recv())["type"] == "welcome"
        for t, _, kind, data in events:
            if kind == "frame":
                msg = {"type": "frame", "capture_time": t, "jpeg": data}
            else:
                msg = {"type": "audio", "first_sample_index": round(t * RATE),
                       "capture_time": t, "pcm": data.tobytes()}  # fmt: skip
            await ws.send(wire.pack(msg))
        await ws.send(wire.pack({"type": "ping", "t": 0.0}))
        while wire.unpack(await ws.recv())["type"] != "pong":
            pass
        await start.wait()  # both robots streamed: their acts now come at the same moments
        out = []
        for i, t in enumerate(acts):
            await ws.send(wire.pack({"type": "act", "request_id": i, "observation_time": t}))
            while (msg := wire.unpack(await ws.recv()))["type"] != "chunk":
                assert msg["type"] != "error", msg
            assert msg["request_id"] == i
            out.append(msg)
        await ws.send(wire.pack({"type": "bye"}))
        return out


async def _two_robots(base: str, streams, acts):
    url = base.replace("http", "ws") + "/v1/stream"
    start = asyncio.Event()

    async def go():
        # the acts start once every streamed frame is encoded or has left the buffer (a batch
        # waits for a second robot only while the pool has nothing else queued)
        want = sum(1 for ev in streams for e in ev if e[2] == "frame")
        async with httpx.AsyncClient() as client:
            for _ in range(600):
                text = (await client.get(base + "/metrics", timeout=10)).text
                done = _metric(text, "ht_frames_encoded_total")
                if done + _metric(text, "ht_frames_skipped_total") >= want:  # all handled
                    break
                await asyncio.sleep(0.05)
        start.set()

    res = await asyncio.gather(*(_robot(url, ev, acts, start) for ev in streams), go())
    return res[:2]


def _serve_two(batch: bool, streams, acts):
    settings = Settings(
        bundle=Path(DEFAULT_BUNDLE_DIR), batch=batch, batch_wait_ms=100.0, infer_workers=1,
        ort_threads=1, keep_warm="off", admission=False,
    )  # fmt: skip
    with serve_in_thread(create_app(settings)) as base:
        wait_ready(base)
        chunks = asyncio.run(_two_robots(base, streams, acts))
        metrics = httpx.get(base + "/metrics", timeout=10).text
    return chunks, metrics


def test_two_sessions_share_encoder_calls_and_get_the_unbatched_chunks(reader) -> None:
    streams = [_stream(reader, 60, seed=11), _stream(reader, 60, seed=12)]
    acts = [1.0 + 0.1 * k for k in range(10)]
    batched, m_on = _serve_two(True, streams, acts)
    plain, m_off = _serve_two(False, streams, acts)
    # the two robots' chunks went through shared audio-encoder and head calls
    shared = _metric(m_on, "ht_encoder_batched_calls_total", encoder="audio")
    assert shared >= len(acts) // 2
    assert _metric(m_on, "ht_batch_size_sum", kind="chunk") > _metric(
        m_on, "ht_batch_size_count", kind="chunk"
    )
    assert _metric(m_off, "ht_encoder_batched_calls_total", encoder="audio") == 0
    assert _metric(m_off, "ht_encoder_calls_total", encoder="audio") == 2 * len(acts)
    assert _metric(m_on, "ht_encoder_calls_total", encoder="audio") < 2 * len(acts)
    for robot in range(2):
        for a, b in zip(batched[robot], plain[robot], strict=True):
            assert a["frame_times"] == b["frame_times"]
            assert a["audio_end_sample"] == b["audio_end_sample"]
            np.testing.assert_allclose(a["actions"], b["actions"], rtol=1e-5, atol=1e-7)
    # the two robots' streams differ, so a mix-up between batch rows would show
    assert not np.allclose(batched[0][-1]["actions"], batched[1][-1]["actions"])


def test_a_dynamically_quantised_graph_is_never_batched_across_sessions(tmp_path, reader) -> None:
    # dynamic quantisation computes a call's activation ranges over all its rows, so one
    # robot's observation would change another's actions; such graphs run a row per call
    from ht_service.quantize import quantize_bundle
    from ht_service.server.batching import compute_chunks

    eps = write_synthetic_dataset(tmp_path / "eps", 2, seed=7)
    dynamic = dict.fromkeys(("vision", "audio", "fusion"), "dynamic")
    q = BundlePolicy(
        quantize_bundle(
            DEFAULT_BUNDLE_DIR, tmp_path / "q", mode="int8", calibration_episodes=eps,
            schemes=dynamic, n_eval=4,
        ),
        threads=1,
    )  # fmt: skip
    streams = [_stream(reader, 60, seed=21), _stream(reader, 60, seed=22)]

    def fed(events):
        s, _, _ = _run_session(q, events, "request", 2, frame_skip=False)
        return s

    together = compute_chunks([fed(ev).plan_chunk(1.9) for ev in streams])
    alone = [compute_chunks([fed(ev).plan_chunk(1.9)])[0] for ev in streams]
    for a, b in zip(together, alone, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
    # the rule matters: the same two rows in one head call come out otherwise
    fe = np.stack([np.stack([f.emb for f in fed(ev).plan_chunk(1.9).chosen]) for ev in streams])
    fe[1] *= 4.0
    ae = np.ones((2, q.audio_dim), np.float32)
    one_call = q.head_normalized(fe, ae)
    per_row = np.concatenate([q.head_normalized(fe[i : i + 1], ae[i : i + 1]) for i in range(2)])
    assert np.abs(one_call - per_row).max() > 1e-6


def test_pool_runs_chunk_batches_before_frame_batches_and_bounds_their_size() -> None:
    import threading

    from ht_service.server.metrics import Metrics
    from ht_service.server.pool import BatchSpec, InferencePool

    pool = InferencePool(1, 64, Metrics())
    ran: list[tuple[str, list]] = []

    def chunks(items, deliver):
        ran.append(("chunk", list(items)))
        return [ValueError(f"bad {i}") if i == 13 else i * 10 for i in items]

    def frames(items, deliver):
        ran.append(("frames", list(items)))
        return list(items)

    chunk_spec = BatchSpec("chunk", chunks, max_items=2, wait_s=0.0, contributors=lambda: 9)
    frame_spec = BatchSpec("frames", frames, max_items=8, wait_s=0.0, contributors=lambda: 9)
    gate = threading.Event()

    async def main():
        busy = asyncio.ensure_future(pool.run("act", gate.wait, 5.0))  # holds the one worker
        await asyncio.sleep(0.05)
        f = [
            asyncio.ensure_future(pool.run_batched("frames", frame_spec, i, priority=1))
            for i in (1, 2)
        ]
        await asyncio.sleep(0.01)
        c = [
            asyncio.ensure_future(pool.run_batched("act", chunk_spec, i))
            for i in (11, 12, 13, 14, 15)
        ]
        await asyncio.sleep(0.05)
        gate.set()
        await busy
        got_c = await asyncio.gather(*c, return_exceptions=True)
        got_f = await asyncio.gather(*f)
        return got_c, got_f

    try:
        got_c, got_f = asyncio.run(main())
    finally:
        pool.shutdown()
    # the frames were queued first, yet every chunk batch ran before them, at most 2 at a time
    assert ran == [
        ("chunk", [11, 12]), ("chunk", [13, 14]), ("chunk", [15]), ("frames", [1, 2])
    ]  # fmt: skip
    assert [r.value for r in got_f] == [1, 2] and {r.batch for r in got_f} == {2}
    assert got_c[0].value == 110 and got_c[1].value == 120 and got_c[4].value == 150
    assert isinstance(got_c[2], ValueError) and got_c[3].value == 140  # fails alone
    assert [r.batch for r in (got_c[0], got_c[3], got_c[4])] == [2, 2, 1]
