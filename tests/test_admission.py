"""Admission control that knows about frame skipping and cross-session batching
(ht_service/server/capacity.py).

Real components throughout: the committed default bundle in ONNX Runtime, its job costs measured
by ``measure_costs`` (one-row and batched calls), real ``StreamSession``s fed an episode's JPEG
frames and audio, their frames and chunks encoded by the server's batching code
(``ht_service.server.batching``) so the sessions' own counters say how many frames were encoded
and how many rows their encoder calls held; and a real uvicorn server on 127.0.0.1 whose
``/readyz`` reports what admission assumed.
"""

from __future__ import annotations

import math
from dataclasses import replace

import httpx
import numpy as np
import pytest
from server_helpers import serve_in_thread, wait_ready

from ht_service import wire
from ht_service.bundle import DEFAULT_BUNDLE_DIR
from ht_service.episodes import EpisodeReader
from ht_service.imaging import ImageLimits
from ht_service.runtime import BundlePolicy
from ht_service.server import batching
from ht_service.server.app import create_app
from ht_service.server.capacity import (
    UTILISATION,
    Capacity,
    encoded_fraction,
    measure_costs,
)
from ht_service.server.session import Hello, StreamSession
from ht_service.server.settings import Settings
from ht_service.synthetic import write_synthetic_dataset

RATE = 32000
BLOCK = 1067  # one control step of 32 kHz audio at 30 Hz
PAPER_OFFSETS = (-45, -30, -15, 0)


@pytest.fixture(scope="module")
def policy() -> BundlePolicy:
    p = BundlePolicy(DEFAULT_BUNDLE_DIR, threads=1)
    p.warm_up()
    return p


@pytest.fixture(scope="module")
def costs(policy: BundlePolicy):
    return measure_costs(policy, max_rows=8)


@pytest.fixture(scope="module")
def reader(tmp_path_factory: pytest.TempPathFactory) -> EpisodeReader:
    return EpisodeReader(write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 1, seed=3)[0])


def _sessions(policy, n: int, h: int, frame_skip: bool = True) -> list[StreamSession]:
    hello = Hello(4, RATE, "int16", 30.0, "tick", h, None, None)
    return [StreamSession(policy, hello, ImageLimits(), frame_skip=frame_skip) for _ in range(n)]


def _stream(sessions: list[StreamSession], reader: EpisodeReader, n_frames: int) -> int:
    """Feed every session the same 30 Hz frames and audio in lockstep, as robots started
    together stream them; each frame step, one batched background encode of every session's
    newest needed frame, and every due tick's chunk computed for all sessions in one batch
    (the pool's two batch kinds, ht_service/server/batching.py). Returns the chunks computed."""
    audio = reader.audio
    chunks = 0
    for i in range(n_frames):
        t = 0.005 + i / 30
        for s in sessions:
            s.add_frame(reader.jpeg(i % reader.n_frames), t)
        while any(s.has_unencoded() for s in sessions):
            batching.encode_frames([(s, s.take_pending(1)) for s in sessions])
        row = (i * BLOCK) % (audio.shape[0] - BLOCK)
        block = np.ascontiguousarray(audio[row : row + BLOCK])
        for s in sessions:
            s.push_audio(block, i * BLOCK, i * BLOCK / RATE)
        due = [(s, s.due_tick()) for s in sessions]
        plans = [s.plan_chunk(d[1]) for s, d in due if d is not None]
        for r in batching.compute_chunks(plans):
            assert not isinstance(r, BaseException), r
        chunks += len(plans)
    return chunks


def _admit_until_refused(cap: Capacity, demand, prefix: str, limit: int = 500) -> int:
    for k in range(limit):
        if cap.admit(f"{prefix}{k}", demand) is not None:
            return k
    raise AssertionError(f"more than {limit} sessions admitted")


def _workers_for(costs, n: int) -> int:
    """Workers whose budget holds about `n` default sessions without batching or frame skip at
    these measured costs: the counts below then do not hinge on how loaded this machine was
    when the costs were measured (a slow machine measures dearer calls)."""
    probe = Capacity(1, costs, 30.0, 30.0, 2, frame_skip=False)
    return max(1, math.ceil(n * probe.cost(probe.demand(30.0, 2), 1.0) / UTILISATION))


def _fits(cap: Capacity, demand, rows: float) -> int:
    """The largest n with n sessions' cost at ``rows`` rows a call within the budget."""
    return max(1, math.floor(cap.budget / cap.cost(demand, rows) + 1e-9))


def test_predicted_encoded_share_follows_offsets_camera_rate_and_h() -> None:
    share = {h: encoded_fraction(PAPER_OFFSETS, 30.0, 30.0, 30.0, h) for h in (1, 2, 3, 4, 6, 8)}
    # h = 2: -15 and -45 are odd, the current frames even: every frame is some chunk's frame
    assert share[1] == share[2] == share[4] == 1.0
    # h = 3 or 6: every offset a multiple of 3, one frame in 3 (a few more at the steady
    # window's edges); h = 8: half
    assert share[3] == pytest.approx(1 / 3, abs=0.01) and share[6] == pytest.approx(1 / 3, abs=0.01)
    assert share[8] == pytest.approx(0.5, abs=0.01)
    # a 60 Hz camera on a 30 Hz bundle at h = 2: offsets of -90, -60, -30 camera frames, a chunk
    # every 4 camera frames: half the frames
    assert encoded_fraction(PAPER_OFFSETS, 30.0, 60.0, 30.0, 2) == pytest.approx(0.5, abs=0.02)


def test_measured_costs_include_batched_calls(policy, costs) -> None:
    assert costs.max_rows == 8 and [r for r, *_ in costs.batched] == [2, 4, 8]
    assert costs.frame_offsets == tuple(policy.frame_offsets)
    for rows, vision, audio, head in costs.batched:
        assert vision > 0 and audio > 0 and head > 0
        # per_row at a measured size is that call's time shared by its rows
        assert costs.per_row(rows) == pytest.approx((vision / rows, audio / rows, head / rows))
    v1, a1, h1 = costs.per_row(1)
    assert (v1, a1, h1) == pytest.approx((costs.vision_s, costs.audio_s, costs.head_s))
    # between measured sizes the call time is interpolated; past the largest, its per-row cost
    v2, v4 = costs.batched[0][1], costs.batched[1][1]
    assert costs.per_row(3)[0] == pytest.approx((v2 + v4) / 2 / 3)
    assert costs.per_row(32) == pytest.approx(costs.per_row(8))
    assert measure_costs(policy, reps=3).batched == ()  # batching off: one-row calls only


def test_frame_skip_admits_more_sessions_as_the_sessions_encode_fewer_frames(
    policy, costs, reader
) -> None:
    # what real sessions encode at h = 3 with frame skipping: about one frame in three
    sessions = _sessions(policy, 2, h=3)
    assert _stream(sessions, reader, 150) >= 2 * 45
    measured = [s.frames_encoded / s.frames_received for s in sessions]
    predicted = encoded_fraction(policy.frame_offsets, 30.0, 30.0, 30.0, 3)
    assert all(predicted - 0.02 <= m <= predicted + 0.06 for m in measured), (measured, predicted)

    workers = _workers_for(costs, 6)
    off = Capacity(workers, costs, 30.0, 30.0, 2, frame_skip=False)
    on = Capacity(workers, costs, 30.0, 30.0, 2, frame_skip=True)
    d_off, d_on = off.demand(30.0, 3), on.demand(30.0, 3)
    assert d_off.encoded_fraction == 1.0 and d_on.encoded_fraction == pytest.approx(predicted)
    n_off = _admit_until_refused(off, d_off, "off")
    n_on = _admit_until_refused(on, d_on, "on")
    assert n_off == _fits(off, d_off, 1.0) and n_on == _fits(on, d_on, 1.0)
    # fewer frames decoded and encoded: the admitted count rises by the cost ratio, no further
    ratio = off.cost(d_off, 1.0) / on.cost(d_on, 1.0)
    assert ratio > 2.0  # the tiny model's frame (decode + encoder) is most of its cost
    assert n_on >= math.floor(n_off * ratio * 0.9) and n_on > 2 * n_off
    for cap in (off, on):
        assert cap.load <= cap.budget + 1e-9
    # at h = 2 every frame is needed: frame skipping changes nothing
    assert on.demand(30.0, 2) == off.demand(30.0, 2)


def test_a_sessions_own_count_raises_its_demand_never_lowers_it(policy, costs, reader) -> None:
    cap = Capacity(_workers_for(costs, 6), costs, 30.0, 30.0, 2, frame_skip=True)
    predicted = cap.demand(30.0, 3)
    # a session that encodes every frame (here: frame skipping off in the session, as a robot
    # with an irregular request cadence makes it) costs what it encodes, not the prediction
    (every,) = _sessions(policy, 1, h=3, frame_skip=False)
    _stream([every], reader, 90)
    assert every.frames_encoded == every.frames_received == 90
    assert cap.admit("every", predicted) is None
    before = cap.load
    assert before == pytest.approx(cap.cost(predicted, 1.0))
    cap.attach("every", every)
    every_demand = replace(predicted, encoded_fraction=1.0)
    assert cap.load == pytest.approx(cap.cost(every_demand, 1.0))
    assert cap.load > 2 * before
    assert cap.snapshot()["frame_skip"]["encoded_fraction_sessions"] == [1.0]
    # a session whose server fell behind (frames left unencoded) is not read as cheaper
    behind = _sessions(policy, 1, h=3)[0]
    for i in range(90):
        behind.add_frame(reader.jpeg(i % reader.n_frames), 0.005 + i / 30)
    assert behind.frames_encoded == 0
    assert cap.admit("behind", predicted) is None
    cap.attach("behind", behind)
    assert cap.load == pytest.approx(cap.cost(every_demand, 1.0) + cap.cost(predicted, 1.0))
    cap.release("every")
    cap.release("behind")
    assert cap.load == 0.0


def test_batching_costs_sessions_at_the_rows_their_calls_held(policy, costs, reader) -> None:
    sessions = _sessions(policy, 4, h=2)
    _stream(sessions, reader, 60)
    # lockstep robots: every vision and audio call held one row of each of the 4 sessions
    for s in sessions:
        assert s.vision_calls > 0 and s.vision_call_rows == 4 * s.vision_calls
        assert s.audio_calls > 0 and s.audio_call_rows == 4 * s.audio_calls
    one_row = measure_costs(policy, reps=3)
    workers = _workers_for(one_row, 6)  # room for the 4 lockstep sessions and more
    on = Capacity(workers, costs, 30.0, 30.0, 2, frame_skip=True)
    off = Capacity(workers, one_row, 30.0, 30.0, 2, frame_skip=True)
    d = on.demand(30.0, 2)
    for i, s in enumerate(sessions):
        for cap in (on, off):
            assert cap.admit(f"s{i}", d) is None
            cap.attach(f"s{i}", s)
    snap = on.snapshot()
    assert snap["batching"]["max_rows"] == 8
    assert snap["batching"]["expected_rows_per_call"] == pytest.approx(4.0)
    assert set(snap["batching"]["per_row_ms_at_rows"]) == {"2", "4", "8"}
    assert off.snapshot()["batching"]["expected_rows_per_call"] == 1.0
    # the load is the sessions' cost with encoder rows at the measured 4-row per-row cost
    assert on.load == pytest.approx(4 * on.cost(d, 4.0))
    assert on.load == pytest.approx(
        4 * (30 * (costs.frame_decode_s + costs.per_row(4)[0]) + 15 * on.costs.chunk_cost(4.0))
    )
    # admission follows: the most sessions whose cost at those rows fits the budget, never more
    n_on = 4 + _admit_until_refused(on, d, "more")
    assert n_on == _fits(on, d, 4.0) and on.load <= on.budget + 1e-9
    assert n_on == on.snapshot()["sessions_at_default_rates"]
    n_off = 4 + _admit_until_refused(off, d, "more")
    assert n_off == _fits(off, d, 1.0)
    # batching changes the count only through the measured per-row costs at 4 rows a call
    assert (n_on - n_off) * (off.cost(d, 1.0) - on.cost(d, 4.0)) >= 0


def test_configured_capacity_is_not_raised_by_batching(policy, costs, reader) -> None:
    sessions = _sessions(policy, 2, h=2)
    _stream(sessions, reader, 30)
    cap = Capacity(1, costs, 30.0, 30.0, 2, configured_sessions=3.0, frame_skip=True)
    d = cap.demand(30.0, 2)
    for i, s in enumerate(sessions):
        assert cap.admit(f"s{i}", d) is None
        cap.attach(f"s{i}", s)
    assert cap.snapshot()["batching"]["expected_rows_per_call"] == 1.0
    assert cap.admit("third", d) is None
    refusal = cap.admit("fourth", d)
    assert refusal is not None and "server at capacity: 3 session(s) use 100%" in refusal


def test_server_measures_batched_costs_and_reports_what_admission_assumes() -> None:
    for batch in (True, False):
        app = create_app(Settings(keep_warm="off", batch=batch, batch_max=4, infer_workers=1))
        with serve_in_thread(app) as url:
            cap = wait_ready(url)["capacity"]
            assert cap["batching"]["max_rows"] == (4 if batch else 1)
            assert set(cap["batching"]["per_row_ms_at_rows"]) == ({"2", "4"} if batch else set())
            assert cap["batching"]["expected_rows_per_call"] == 1.0  # nothing shared yet
            assert cap["frame_skip"] == {
                "on": True,
                "encoded_fraction_at_default_rates": 1.0,  # the default bundle's h = 2
                "encoded_fraction_sessions": [],
            }
            assert cap["budget_worker_s_per_s"] == pytest.approx(UTILISATION)
            # a robot at h = 3 is admitted at a third of the frames; its demand is the load
            port = int(url.rsplit(":", 1)[1])
            import websockets.sync.client as wsc

            with wsc.connect(f"ws://127.0.0.1:{port}/v1/stream") as ws:
                ws.send(
                    wire.pack(
                        {"type": "hello", "protocol": 1, "audio_channels": 4,
                         "audio_rate_hz": RATE, "audio_dtype": "int16",
                         "camera_rate_hz": 30.0, "mode": "tick", "h": 3}
                    )
                )  # fmt: skip
                assert wire.unpack(ws.recv())["type"] == "welcome"
                now = httpx.get(url + "/readyz").json()["capacity"]
                ms = now["job_costs_ms"]
                share = encoded_fraction(PAPER_OFFSETS, 30.0, 30.0, 30.0, 3)
                expect = (
                    30 * share * (ms["frame_decode_s"] + ms["vision_s"])
                    + 10 * (ms["frontend_s"] + ms["audio_s"] + ms["head_s"])
                ) / 1e3
                assert now["load_worker_s_per_s"] == pytest.approx(expect, rel=0.01, abs=2e-4)
                # the session is attached (stream.py): its counters will refine the estimate
                assert now["frame_skip"]["encoded_fraction_sessions"] == [round(share, 4)]
