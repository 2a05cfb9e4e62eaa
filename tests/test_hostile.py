"""Hostile input and overload: every case of docs/serving.md's hostile-input list, through a
live server on 127.0.0.1, plus a test per close code and HTTP status the docs list.

The server is the committed default bundle (no torch needed) in a thread; the deadlines are
shortened so the timeouts can be observed in a second or two.
"""

from __future__ import annotations

import contextlib
import json
import logging
import resource
import select
import socket
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from hostile_tools import (
    TOKEN,
    RawWs,
    forge_episode,
    hello,
    image_file,
    jpeg_declaring,
    many_scan_jpeg,
    png_header,
    rgb_jpeg,
    ws_frame,
)
from server_helpers import serve_in_thread, wait_ready

from ht_service import wire
from ht_service.bundle import DEFAULT_BUNDLE_DIR
from ht_service.server.app import create_app
from ht_service.server.settings import Settings

pytestmark = pytest.mark.skipif(
    not (DEFAULT_BUNDLE_DIR / "manifest.json").is_file(), reason="default bundle not built"
)
AUTH = {"Authorization": f"Bearer {TOKEN}"}
AUTH_HEADERS = tuple(AUTH.items())
MSGPACK = {"content-type": "application/msgpack", **AUTH}
HEADER_S, BODY_S, HELLO_S = 1.0, 1.0, 2.0
BAD_FRAMES = {
    "jpeg 65000x65000": (jpeg_declaring(65000, 65000), 413),
    "png 50000x1 (225 bytes)": (png_header(50000, 1), 413),
    "png 16000000x1": (png_header(16_000_000, 1), 413),
    "png 4097x1024": (png_header(4097, 1024), 413),
    "png 4000x500 (aspect 8)": (png_header(4000, 500), 413),
    "grayscale jpeg": (image_file("JPEG", "L"), 400),
    "cmyk jpeg": (image_file("JPEG", "CMYK"), 400),
    "rgba png": (image_file("PNG", "RGBA"), 400),
    "palette png": (image_file("PNG", "P"), 400),
    "gif": (image_file("GIF"), 400),
    "tiff": (image_file("TIFF"), 400),
    "bmp": (image_file("BMP"), 400),
    "webp": (image_file("WEBP"), 400),
    "ico": (image_file("ICO"), 400),
    "jpeg with 200 scans": (many_scan_jpeg(200), 400),
    "garbage": (b"\xff\xd8garbage", 400),
}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from ht_service.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("data")
    (src,) = write_synthetic_dataset(root, 1, seed=5, n_steps=24)
    for kind in ("sparse_audio", "nan_times", "bomb_frame", "object_dtype"):
        forge_episode(src, root / f"{kind}.h5", kind)
    return root


@pytest.fixture(scope="module")
def srv(data_root: Path):
    settings = Settings(
        token=TOKEN,
        max_message_bytes=1 << 20,
        header_timeout_s=HEADER_S,
        body_timeout_s=BODY_S,
        hello_timeout_s=HELLO_S,
        body_min_rate=8192,
        data_root=data_root,
        keep_warm="off",
        capacity=64.0,  # admission has its own test; here sessions must not be refused
    )
    app = create_app(settings)
    with serve_in_thread(app) as url:
        wait_ready(url, token=TOKEN)
        yield url


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def _act_body(frames: list) -> bytes:
    return wire.pack(
        {"audio": np.zeros((3200, 4), np.int16), "audio_rate_hz": 32000, "frames": frames}
    )


def _no_repr(text: str) -> None:
    assert " at 0x" not in text and "Traceback" not in text, text


def _session(port: int, headers=AUTH_HEADERS, **kw) -> RawWs:
    ws = RawWs(port, headers=headers)
    ws.send(wire.pack(hello(**kw)))
    op, payload = ws.recv()
    assert op == 2 and wire.unpack(payload)["type"] == "welcome", payload
    return ws


# -- 1. cost bounds before work ------------------------------------------------------------------


def test_image_bombs_and_other_formats_are_refused_from_the_header(srv):
    """Every hostile frame of the issue: 413 (limits) or 400 (format, mode, scans) naming the
    frame and the limit, answered fast, no object repr, and the keep-alive connection kept."""
    good = rgb_jpeg()
    with httpx.Client(base_url=srv, timeout=30) as client:
        for name, (data, status) in BAD_FRAMES.items():
            t0 = time.perf_counter()
            r = client.post("/v1/act", content=_act_body([good, good, data, good]), headers=MSGPACK)
            took = time.perf_counter() - t0
            assert r.status_code == status, (name, r.status_code, r.text)
            err = r.json()["error"]
            assert err["field"] == "frames[2]", (name, err)
            assert err["code"] == ("too_large" if status == 413 else "bad_frame"), (name, err)
            _no_repr(err["message"])
            assert took < 2.0, (name, took)  # nothing was decoded (that takes 3-14 s)
            assert r.headers.get("connection", "").lower() != "close", name
        # the same connection still serves a good request
        r = client.post("/v1/act", content=_act_body([good] * 4), headers=MSGPACK)
        assert r.status_code == 200, r.text
    for name, detail in (("jpeg 65000x65000", "limit"), ("png 50000x1 (225 bytes)", "4096")):
        body = _act_body([good, BAD_FRAMES[name][0], good, good])
        r = httpx.post(srv + "/v1/act", content=body, headers=MSGPACK)
        assert detail in r.json()["error"]["message"], r.text


def test_image_bombs_close_the_stream_with_4400_and_spare_other_sessions(srv):
    port = _port(srv)
    other = _session(port)  # another robot, streaming meanwhile
    for name in ("jpeg 65000x65000", "png 50000x1 (225 bytes)", "grayscale jpeg", "gif"):
        ws = _session(port)
        t0 = time.perf_counter()
        ws.send(wire.pack({"type": "frame", "capture_time": 1.5, "jpeg": BAD_FRAMES[name][0]}))
        code, reason, _ = ws.read_close()
        assert code == 4400, (name, code, reason)
        assert "frame at capture_time 1.500000" in reason, reason
        _no_repr(reason)
        assert time.perf_counter() - t0 < 1.0
    other.send(wire.pack({"type": "ping", "t": 2.0}))
    assert wire.unpack(other.recv()[1])["type"] == "pong"
    other.send(wire.pack({"type": "bye"}))
    assert other.read_close()[0] == 1000


def _multipart_meta(meta: str) -> dict:
    good = rgb_jpeg()
    files = {"meta": (None, meta), "audio": ("a", b"\0" * 8 * 3200, "application/octet-stream")}
    for i in range(4):
        files[f"frame{i}"] = (f"f{i}.jpg", good, "image/jpeg")
    return files


def test_json_depth_and_number_length_are_limited(srv):
    base = '{"audio_rate_hz": 32000, "audio_channels": 4, "audio_dtype": "int16"'
    cases = {
        "5000-digit int": base + ', "request_id": ' + "9" * 5000 + "}",
        "[ x 60000": "[" * 60000,
        "depth 40": base + ', "x": ' + "[" * 40 + "]" * 40 + "}",
        "NaN": base + ', "observation_time": NaN}',
        "1e999": base + ', "observation_time": 1e999}',
    }
    for name, meta in cases.items():
        r = httpx.post(srv + "/v1/act", files=_multipart_meta(meta), headers=AUTH)
        assert r.status_code == 400, (name, r.status_code, r.text[:300])
        assert r.json()["error"]["code"] == "bad_json", (name, r.text[:300])
    r = httpx.post(srv + "/v1/act", files=_multipart_meta("x" * 70000), headers=AUTH)
    assert r.status_code in (400, 413) and "64" in r.text  # the meta part's own cap
    r = httpx.post(srv + "/v1/act", files=_multipart_meta(base + "}"), headers=AUTH)
    assert r.status_code == 200, r.text
    json_hdr = {"content-type": "application/json", **AUTH}
    for body in ("[" * 50000, '{"episodes": ["a"], "stride": ' + "1" * 5000 + "}"):
        r = httpx.post(srv + "/v1/score", content=body, headers=json_hdr)
        assert r.status_code == 400 and r.json()["error"]["code"] == "bad_json", r.text[:300]


def _score(srv: str, names: list[str]) -> dict:
    r = httpx.post(
        srv + "/v1/score",
        content=json.dumps({"episodes": names}),
        headers={"content-type": "application/json", **AUTH},
    )
    assert r.status_code == 202, r.text
    assert r.json()["status"] in ("queued", "running", "done")  # the status at that moment
    job = r.json()["job_id"]
    deadline = time.monotonic() + 60
    while True:
        st = httpx.get(f"{srv}/v1/score/{job}", headers=AUTH).json()
        if st["status"] in ("done", "failed", "cancelled"):
            break
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert st["status"] == "done", st
    return httpx.get(f"{srv}/v1/score/{job}/result", headers=AUTH).json()


def test_episode_uploads_are_checked_before_any_read(srv, data_root):
    """A 2**28-row audio dataset with nothing stored, a NaN time, a bomb frame, a string
    dtype: each episode fails alone with a clear message, none costs memory, the good one
    scores."""
    peak0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    forged = ["sparse_audio.h5", "nan_times.h5", "bomb_frame.h5", "object_dtype.h5"]
    res = _score(srv, [*forged, "ep_0000.h5"])
    peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak0) / 1024
    eps = {e["name"]: e for e in res["episodes"]}
    assert eps["ep_0000.h5"]["ok"] and eps["ep_0000.h5"]["steps"] == 24
    want = {
        "sparse_audio.h5": "audio/samples declares shape (268435456, 4)",
        "nan_times.h5": "steps/time_s holds a non-finite time (nan) at row 3",
        "bomb_frame.h5": "50000x1 has a side over the limit of 4096",
        "object_dtype.h5": "steps/time_s has dtype",
    }
    for name, text in want.items():
        e = eps[name]
        assert not e["ok"] and text in e["error"], (name, e["error"])
        assert str(data_root) not in e["error"]  # the file's name, not the server's path
        _no_repr(e["error"])
    assert peak_mb < 400, peak_mb  # the sparse dataset alone would have been 2 GiB
    # the same forgery uploaded (the 342 KB file): refused the same way
    upload = (data_root / "sparse_audio.h5").read_bytes()
    files = [("episodes", ("forged.h5", upload, "application/x-hdf5"))]
    r = httpx.post(srv + "/v1/score", files=files, headers=AUTH)
    assert r.status_code == 202, r.text
    job = r.json()["job_id"]
    deadline = time.monotonic() + 30
    while httpx.get(f"{srv}/v1/score/{job}", headers=AUTH).json()["status"] != "done":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    (ep,) = httpx.get(f"{srv}/v1/score/{job}/result", headers=AUTH).json()["episodes"]
    assert not ep["ok"], ep
    assert ep["error"].startswith("EpisodeError: forged.h5: audio/samples declares"), ep


def test_episode_reader_refuses_forged_layouts(data_root):
    from ht_service.episodes import EpisodeError, EpisodeReader

    with pytest.raises(EpisodeError, match=r"stores \d+ bytes of it"):
        EpisodeReader(data_root / "sparse_audio.h5")
    with pytest.raises(EpisodeError, match="non-finite time"):
        EpisodeReader(data_root / "nan_times.h5")
    with EpisodeReader(data_root / "ep_0000.h5") as r:
        r.verify()  # a real episode passes every check


# -- 2. no unauthenticated lockout -------------------------------------------------------------


def test_pre_hello_sockets_do_not_lock_out_an_authenticated_robot(srv):
    port = _port(srv)
    idle = [RawWs(port) for _ in range(32)]  # one peer, no hello, no token
    try:
        t0 = time.perf_counter()
        robot = _session(port, headers=(), token=TOKEN)  # token in the hello
        header_robot = _session(port)  # token in the header
        took = time.perf_counter() - t0
        ready = httpx.get(srv + "/readyz", headers=AUTH).json()
        assert ready["sessions"] == 2  # the 32 never counted as sessions
        assert ready["pending_connections"] <= 8  # HT_MAX_PENDING_PER_PEER
        for ws in (robot, header_robot):
            ws.send(wire.pack({"type": "bye"}))
            assert ws.read_close()[0] == 1000
        assert took < 2.0, took
        codes = [ws.read_close()[0] for ws in idle]  # evicted (1013) or timed out (4408)
        assert set(codes) <= {1013, 4408} and 1013 in codes, codes
        assert time.perf_counter() - t0 < HELLO_S + 3
    finally:
        for ws in idle:
            ws.close()
    metrics = httpx.get(srv + "/metrics", headers=AUTH).text
    assert 'ht_sessions_refused_total{reason="pending_evicted"}' in metrics


def test_half_open_http_requests_are_closed_within_the_deadlines(srv):
    """20 dripping header blocks, 19 short bodies and one body trickling at 1 KB/s: the server
    closes every one within HT_HEADER_TIMEOUT_S / the body rule (+ slack); a body that arrives
    steadily above the minimum rate, for longer than the grace, is served."""
    port = _port(srv)
    socks = []
    t0 = time.perf_counter()
    post = (
        b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n"
        b"Authorization: Bearer " + TOKEN.encode() + b"\r\nContent-Length: 50000\r\n\r\nab"
    )
    for i in range(40):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Drip: " if i % 2 else post)
        s.settimeout(0.05)
        socks.append(s)
    open_ = set(range(40))
    closed_after: dict[int, float] = {}
    next_drip = 0.0
    while open_ and time.perf_counter() < t0 + 10:
        if time.perf_counter() >= next_drip:  # every 50 ms
            next_drip = time.perf_counter() + 0.05
            for i in open_:
                with contextlib.suppress(OSError):
                    if i % 2:
                        socks[i].sendall(b"a")  # one header byte at a time, forever
                    elif i == 0:
                        socks[i].sendall(b"x" * 50)  # 1 KB/s, below the minimum rate
        ready, _, _ = select.select([socks[i] for i in open_], [], [], 0.02)
        for s in ready:
            i = socks.index(s)
            try:
                gone = s.recv(4096) == b""
            except OSError:
                gone = True
            if gone:
                closed_after[i] = time.perf_counter() - t0
                open_.discard(i)
                s.close()
    assert not open_, f"still open after 10 s: {sorted(open_)}"
    drips = [closed_after[i] for i in range(1, 40, 2)]
    bodies = [closed_after[i] for i in range(2, 40, 2)]
    assert min(drips) > HEADER_S - 0.1 and max(drips) < HEADER_S + 1.5, drips
    assert min(bodies) > BODY_S - 0.1 and max(bodies) < BODY_S + 1.5, bodies
    # the trickle: allowed 1 s + bytes / 8192 B/s, so it is cut at ~1.3 s, not kept alive
    assert closed_after[0] < BODY_S + 1.5, closed_after[0]
    # a body that arrives steadily at ~3x the minimum rate for ~2 s (past the grace) is served
    body = _act_body([rgb_jpeg()] * 4)
    s = socket.create_connection(("127.0.0.1", port), timeout=20)
    s.sendall(
        b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n"
        b"Authorization: Bearer " + TOKEN.encode() + b"\r\nConnection: close\r\n"
        b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n"
    )
    step = len(body) // 20
    t1 = time.perf_counter()
    for k in range(0, len(body), step):
        s.sendall(body[k : k + step])
        time.sleep(0.1)
    reply = b""
    while chunk := s.recv(65536):
        reply += chunk
    s.close()
    assert time.perf_counter() - t1 > BODY_S + 0.5
    assert reply.startswith(b"HTTP/1.1 200"), reply[:200]
    metrics = httpx.get(srv + "/metrics", headers=AUTH).text
    for phase in ("header", "body"):
        line = f'ht_http_deadline_closes_total{{phase="{phase}"}} '
        value = next(x for x in metrics.splitlines() if x.startswith(line)).split()[-1]
        assert float(value) >= 20, (phase, value)


# -- 3. admission --------------------------------------------------------------------------


def test_admission_refuses_sessions_beyond_capacity_with_1013():
    # without frame skipping a robot's frames cost in proportion to its camera rate (with it, a
    # 60 Hz camera on this 30 Hz bundle needs half its frames: tests/test_admission.py)
    app = create_app(Settings(capacity=2.0, keep_warm="off", frame_skip=False))
    with serve_in_thread(app) as url:
        ready = wait_ready(url)
        cap = ready["capacity"]
        assert cap["sessions_at_default_rates"] == 2 and cap["source"].startswith("configured")
        assert set(cap["job_costs_ms"]) == {
            "frame_decode_s", "vision_s", "frontend_s", "audio_s", "head_s",
        }  # fmt: skip
        port = _port(url)
        a, b = _session(port, headers=()), _session(port, headers=())
        ready = httpx.get(url + "/readyz").json()
        assert ready["capacity"]["load_fraction"] == pytest.approx(1.0, abs=1e-3)
        third = RawWs(port)
        third.send(wire.pack(hello()))
        code, reason, _ = third.read_close()
        assert code == 1013 and "capacity" in reason, (code, reason)
        a.send(wire.pack({"type": "bye"}))
        assert a.read_close()[0] == 1000
        time.sleep(0.1)
        # a slot is free again; a robot at twice the camera rate needs more than one slot
        fast = RawWs(port)
        fast.send(wire.pack(hello(camera_rate_hz=60.0)))
        assert fast.read_close()[0] == 1013
        c = _session(port, headers=())
        metrics = httpx.get(url + "/metrics").text
        assert 'ht_sessions_refused_total{reason="capacity"} 2.0' in metrics
        assert "ht_capacity_sessions 2.0" in metrics
        for ws in (b, c):
            ws.send(wire.pack({"type": "bye"}))
            ws.read_close()
    measured = create_app(Settings(keep_warm="off"))
    with serve_in_thread(measured) as url:
        cap = wait_ready(url)["capacity"]
        assert cap["source"] == "measured at start-up" and cap["sessions_at_default_rates"] >= 1
        assert cap["budget_worker_s_per_s"] == pytest.approx(0.8 * cap["workers"])


# -- 4. quiet logs ---------------------------------------------------------------------------


def test_disconnects_and_malformed_frames_log_one_line_without_a_traceback(srv, caplog):
    uv = logging.getLogger("uvicorn.error")
    uv.addHandler(caplog.handler)
    try:
        with caplog.at_level(logging.INFO):
            port = _port(srv)
            s = socket.create_connection(("127.0.0.1", port))
            s.sendall(
                b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n"
                b"Authorization: Bearer " + TOKEN.encode() + b"\r\nContent-Length: 1000\r\n\r\nab"
            )
            time.sleep(0.2)
            s.close()
            ws = RawWs(port, headers=AUTH_HEADERS)
            ws.send_raw(ws_frame(1, b"\xff\xfe invalid"))
            assert ws.read_close()[0] == 1007
            ws = _session(port)
            ws.send(b"\xc1 not msgpack")
            assert ws.read_close()[0] == 4400
            time.sleep(0.3)
    finally:
        uv.removeHandler(caplog.handler)
    seen: set[int] = set()
    records = [
        r
        for r in caplog.records
        if r.name.startswith(("ht_service", "uvicorn")) and not (id(r) in seen or seen.add(id(r)))
    ]
    assert not [r for r in records if r.exc_info], [r.getMessage() for r in records if r.exc_info]
    text = "\n".join(r.getMessage() for r in records)
    assert "internal error" not in text and "Exception in ASGI" not in text, text
    gone = [r for r in records if "disconnected before its POST /v1/act" in r.getMessage()]
    assert len(gone) == 1 and gone[0].levelno == logging.WARNING
    utf8 = [r for r in records if "invalid UTF-8" in r.getMessage()]
    assert len(utf8) == 1 and utf8[0].levelno == logging.WARNING
    bad = [r for r in records if "closing (4400)" in r.getMessage()]
    assert len(bad) == 1 and bad[0].getMessage().startswith("session s")
    assert bad[0].levelno == logging.WARNING


# -- 5. docs = behaviour: every close code and status ------------------------------------------


def _close_of(port: int, messages: list, headers=AUTH_HEADERS, hello_first=True):
    ws = RawWs(port, headers=headers)
    if hello_first:
        ws.send(wire.pack(hello()))
        assert wire.unpack(ws.recv()[1])["type"] == "welcome"
    for m in messages:
        if isinstance(m, tuple):
            ws.send_raw(m[0])
        else:
            ws.send(m if isinstance(m, (bytes, str)) else wire.pack(m))
    return ws.read_close()


def test_every_documented_close_code(srv):
    port = _port(srv)
    audio = {"type": "audio", "first_sample_index": 0, "capture_time": 0.0, "pcm": b"\0" * 8}
    cases = {
        1000: [{"type": "bye"}],
        1002: [(ws_frame(2, b"unmasked", mask=False),)],
        1003: ["a text frame"],
        1007: [(ws_frame(1, b"\xc3\x28"),)],
        1009: [b"\0" * ((1 << 20) + 1)],
        4400: [{"type": "launch"}],
        4409: [wire.pack(hello())],
        4422: [dict(audio, capture_time=float("nan"))],
    }
    for code, messages in cases.items():
        got, reason, _ = _close_of(port, messages)
        assert got == code, (code, got, reason)
        if code not in (1002, 1007):  # closed by the WebSocket layer, before the app
            assert reason, code
    # 4422 after the hello: a negative or >= 2**63 sample index, a NaN observation time
    for bad in (
        dict(audio, first_sample_index=-1),
        dict(audio, first_sample_index=2**63),
        {"type": "act", "observation_time": float("nan")},
    ):
        assert _close_of(port, [bad])[0] == 4422, bad
    ws = RawWs(port, headers=(("Authorization", "Bearer wrong-token"),))
    assert ws.read_close()[0] == 4401
    ws = RawWs(port)  # no header: the hello must carry the token
    ws.send(wire.pack(hello(token="wrong")))
    assert ws.read_close()[0] == 4401
    for headers in ((), AUTH_HEADERS):
        ws = RawWs(port, headers=headers)
        ws.send(wire.pack({"type": "act"}))
        assert ws.read_close()[0] == 4409
    ws = RawWs(port, headers=AUTH_HEADERS)
    ws.send(wire.pack(hello(audio_rate_hz=5)))
    assert ws.read_close()[0] == 4422
    t0 = time.perf_counter()
    ws = RawWs(port, headers=AUTH_HEADERS)
    assert ws.read_close()[:2] == (4408, "no hello message in time")
    assert HELLO_S - 0.2 < time.perf_counter() - t0 < HELLO_S + 1.5


def test_token_precedence_extra_fields_and_the_audio_window(srv):
    port = _port(srv)
    # a good header wins over a wrong hello token; a wrong header loses to a good hello token
    ws = _session(port, token="wrong-but-ignored", some_future_field=[1, 2])
    ws.send(wire.pack({"type": "ping", "t": 1.0, "extra": "ignored"}))
    assert wire.unpack(ws.recv()[1])["type"] == "pong"
    ws.send(wire.pack({"type": "bye"}))
    assert ws.read_close()[0] == 1000
    ws = RawWs(port, headers=(("Authorization", "Bearer nope-nope"),))
    ws.send(wire.pack(hello(token=TOKEN)))
    assert ws.read_close()[0] == 4401
    # the exact window length, for stream and HTTP-only clients alike
    model = httpx.get(srv + "/v1/model", headers=AUTH).json()
    window = model["serving"]["audio_window_s"]
    from ht_service.frontend import FrontendConfig

    fc = FrontendConfig.from_dict(model["frontend"])
    assert window == pytest.approx(fc.span_seconds()) and window > 2.0
    ws = RawWs(port, headers=AUTH_HEADERS)
    ws.send(wire.pack(hello()))
    welcome = wire.unpack(ws.recv()[1])
    assert welcome["audio_window_s"] == window
    ws.close()
    good = rgb_jpeg()
    n = round(window * 32000)
    for samples, full in ((32000 * 2, False), (n, True)):
        body = wire.pack(
            {"audio": np.ones((samples, 4), np.int16), "audio_rate_hz": 32000, "frames": [good] * 4}
        )
        reply = wire.unpack(httpx.post(srv + "/v1/act", content=body, headers=MSGPACK).content)
        assert reply["audio_window_s"] == window
        assert (reply["audio_real_fraction"] == pytest.approx(1.0, abs=1e-4)) == full, reply


def test_tick_counter_survives_a_capture_time_jump(srv):
    """A jump of 10**6 s in the audio's capture time re-anchors the tick clock: the tick
    number moves by one, not by 15 million, and nothing is counted as skipped for it."""
    port = _port(srv)
    ws = _session(port, mode="tick", h=2)
    jpeg = rgb_jpeg()
    block = 1067  # ~33 ms at 32 kHz
    index, t = 0, 0.0
    ws.send(wire.pack({"type": "frame", "capture_time": 0.0, "jpeg": jpeg}))
    for k in range(30):
        if k == 20:
            t += 1e6  # the jump
            ws.send(wire.pack({"type": "frame", "capture_time": t, "jpeg": jpeg}))
        pcm = np.zeros((block, 4), np.int16).tobytes()
        ws.send(
            wire.pack({"type": "audio", "first_sample_index": index, "capture_time": t, "pcm": pcm})
        )
        index += block
        t += block / 32000
        time.sleep(0.005)
    ws.send(wire.pack({"type": "bye"}))
    code, _, msgs = ws.read_close()
    assert code == 1000
    chunks = [m for m in map(wire.unpack, msgs) if m.get("type") == "chunk"]
    assert len(chunks) >= 5
    ticks = [c["tick"] for c in chunks]
    assert ticks == sorted(ticks) and max(ticks) < 40, ticks
    assert sum(c["skipped_ticks"] for c in chunks) < 20
    assert any(c["observation_time"] > 1e6 for c in chunks)


def test_every_documented_http_status(srv, data_root):
    h = AUTH
    assert httpx.get(srv + "/healthz").status_code == 200
    head = httpx.head(srv + "/healthz")
    assert head.status_code == 200 and head.content == b""
    assert httpx.get(srv + "/readyz").status_code == 401
    assert httpx.put(srv + "/v1/act", headers=h).status_code == 405
    assert httpx.get(srv + "/v1/score/nope", headers=h).status_code == 404
    r = httpx.post(srv + "/v1/act", content=b"{}", headers={"content-type": "text/plain", **h})
    assert r.status_code == 415
    r = httpx.post(srv + "/v1/act", content=b"\0" * ((1 << 20) + 1), headers=MSGPACK)
    assert r.status_code == 413
    r = httpx.post(srv + "/v1/act", content=b"\xc1", headers=MSGPACK)
    assert r.status_code == 400 and r.json()["error"]["code"] == "bad_msgpack"
    r = httpx.post(srv + "/v1/act", content=_act_body([rgb_jpeg()] * 3), headers=MSGPACK)
    assert r.status_code == 422
    json_hdr = {"content-type": "application/json", **h}
    r = httpx.post(srv + "/v1/score", content='{"episodes": ["../x.h5"]}', headers=json_hdr)
    assert r.status_code == 400 and r.json()["error"]["code"] == "bad_path"
    # 409 for a job still queued behind a long one; a running job may be cancelled
    names = ["ep_0000.h5"] * 60
    long = httpx.post(srv + "/v1/score", content=json.dumps({"episodes": names}), headers=json_hdr)
    short = httpx.post(srv + "/v1/score", content='{"episodes": ["ep_0000.h5"]}', headers=json_hdr)
    assert long.status_code == short.status_code == 202
    r = httpx.get(f"{srv}/v1/score/{short.json()['job_id']}/result", headers=h)
    assert r.status_code == 409 and r.json()["error"]["code"] == "not_done"
    httpx.delete(f"{srv}/v1/score/{long.json()['job_id']}", headers=h)
    deadline = time.monotonic() + 30
    while httpx.get(f"{srv}/v1/score/{short.json()['job_id']}", headers=h).json()["status"] != (
        "done"
    ):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert httpx.get(f"{srv}/v1/score/{long.json()['job_id']}", headers=h).json()["status"] in (
        "cancelled",
        "done",
    )


def test_not_ready_and_busy():
    """503 and WS 1013 before the bundle is loaded; 429 when the inference queue is full."""
    from ht_service.server.app import _default_policy_factory

    release = threading.Event()

    def slow_factory(bundle_dir, settings):
        release.wait(30)
        return _default_policy_factory(bundle_dir, settings)

    settings = Settings(
        keep_warm="off", max_queue=1, infer_workers=1, debug_infer_delay_s=0.4, capacity=8.0
    )
    app = create_app(settings, policy_factory=slow_factory)
    with serve_in_thread(app) as url:
        r = httpx.get(url + "/readyz")
        assert r.status_code == 503 and r.json()["ready"] is False
        r = httpx.post(url + "/v1/act", content=_act_body([rgb_jpeg()] * 4), headers=MSGPACK)
        assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
        ws = RawWs(_port(url))
        code, reason, _ = ws.read_close()
        assert code == 1013 and "not ready" in reason
        release.set()
        wait_ready(url)
        body = _act_body([rgb_jpeg()] * 4)

        def post(out: list) -> None:
            out.append(httpx.post(url + "/v1/act", content=body, headers=MSGPACK, timeout=30))

        got: list = []
        threads = [threading.Thread(target=post, args=(got,)) for _ in range(5)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        codes = sorted(r.status_code for r in got)
        assert 429 in codes and 200 in codes and set(codes) <= {200, 429}, codes
        busy = next(r for r in got if r.status_code == 429)
        assert busy.json()["error"]["code"] == "busy"
