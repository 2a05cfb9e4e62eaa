"""Property-based hostile traffic against a live server process.

Hypothesis generates WebSocket sessions (a hello, then a handful of messages: fuzzed protocol
maps, arbitrary msgpack, arrays of any dtype and shape, hostile images, text and invalid UTF-8
frames, oversized and broken frames) and HTTP requests (every endpoint and method, msgpack,
multipart and JSON bodies with fuzzed fields, deep nesting, long numbers, hostile images,
garbage request lines), sends them over real connections to ``python -m ht_service.server`` on
127.0.0.1, and checks after every one: no 5xx, no close 1011, only documented close codes. At
the end: the server is alive, its log holds no traceback, its peak resident memory stayed
under the bound below, and a normal session is still served.

``HT_FUZZ_MESSAGES`` sets the message budget (default 3000);
``scripts/hostile-run.sh`` runs 10 000 and prints the report.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
from collections import Counter
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from hostile_tools import (
    TOKEN,
    RawWs,
    ServerProcess,
    hello,
    image_file,
    jpeg_declaring,
    many_scan_jpeg,
    png_header,
    rgb_jpeg,
    ws_frame,
)

from ht_service import wire
from ht_service.bundle import DEFAULT_BUNDLE_DIR

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

pytestmark = pytest.mark.skipif(
    not (DEFAULT_BUNDLE_DIR / "manifest.json").is_file(), reason="default bundle not built"
)

MESSAGES = int(os.environ.get("HT_FUZZ_MESSAGES", "3000"))
MAX_MESSAGE = 1 << 20
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# close codes docs/protocol.md §5.5 lists (1011 is a server bug and fails the run)
DOCUMENTED_CLOSES = {1000, 1002, 1003, 1007, 1009, 1013, 4400, 4401, 4408, 4409, 4422}
# Peak memory bound over the baseline (a warmed-up server that has served one session):
# /v1/act decodes its 4 frames in one worker, each at most HT_MAX_FRAME_PIXELS (4096^2) RGB:
# 48 MiB decoded + Pillow's 64 MiB RGBX image while decoding + 64 MiB when preprocessing
# resizes it; 4 frames held at once and one in flight = 4 x 48 + 128 = 320 MiB. Plus one
# message of HT_MAX_MESSAGE_BYTES (1 MiB here) in flight per connection and allocator slack:
# 384 MiB. Before the limits, one 225-byte PNG cost 2.5 GB.
MEMORY_BOUND_MIB = 384

STATS: Counter[str] = Counter()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    from ht_service.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("fuzz-data")
    write_synthetic_dataset(root, 1, seed=2, n_steps=12)
    logs = tmp_path_factory.mktemp("fuzz-log")
    proc = ServerProcess(
        {
            "HT_TOKEN": TOKEN,
            "HT_MAX_MESSAGE_BYTES": str(MAX_MESSAGE),
            "HT_HELLO_TIMEOUT_S": "2",
            "HT_HEADER_TIMEOUT_S": "2",
            "HT_BODY_TIMEOUT_S": "2",
            "HT_DATA_ROOT": str(root),
            "HT_CAPACITY": "64",  # admission is tested elsewhere; here nothing is refused
            "HT_MAX_JOBS": "4",
        },
        logs / "server.log",
    )
    try:
        proc.wait_ready(TOKEN)
        _normal_session(proc.port)
        proc.baseline = proc.memory_kib()  # type: ignore[attr-defined]
        t0 = time.perf_counter()
        yield proc
        STATS["seconds"] = round(time.perf_counter() - t0, 1)
        _final_checks(proc)
    finally:
        proc.stop()


def _normal_session(port: int) -> dict:
    """A well-behaved robot: hello, a frame, audio, an act: it must get its chunk."""
    ws = RawWs(port, headers=tuple(AUTH.items()))
    ws.send(wire.pack(hello()))
    assert wire.unpack(ws.recv()[1])["type"] == "welcome"
    ws.send(wire.pack({"type": "frame", "capture_time": 0.0, "jpeg": rgb_jpeg()}))
    pcm = np.zeros((3200, 4), np.int16).tobytes()
    ws.send(wire.pack({"type": "audio", "first_sample_index": 0, "capture_time": 0.0, "pcm": pcm}))
    ws.send(wire.pack({"type": "act", "request_id": 1, "observation_time": 0.05}))
    reply = wire.unpack(ws.recv()[1])
    assert reply["type"] == "chunk" and reply["actions"].shape[1] == 6, reply
    ws.send(wire.pack({"type": "bye"}))
    assert ws.read_close()[0] == 1000
    return reply


def _final_checks(proc: ServerProcess) -> None:
    assert proc.alive(), proc.log()[-3000:]
    _normal_session(proc.port)
    r = httpx.get(proc.url + "/readyz", headers=AUTH)
    assert r.status_code == 200
    mem = proc.memory_kib()
    base = proc.baseline  # type: ignore[attr-defined]
    STATS["baseline_rss_mib"] = base["VmRSS"] // 1024
    STATS["peak_rss_mib"] = mem["VmHWM"] // 1024
    STATS["peak_over_baseline_mib"] = (mem["VmHWM"] - base["VmRSS"]) // 1024
    log = proc.log()
    STATS["log_lines"] = log.count("\n")
    report = dict(STATS)
    print("\nhostile run:", json.dumps(report, sort_keys=True))
    if os.environ.get("HT_FUZZ_LOG"):
        Path(os.environ["HT_FUZZ_LOG"]).write_text(log)
    if os.environ.get("HT_FUZZ_REPORT"):
        Path(os.environ["HT_FUZZ_REPORT"]).write_text(json.dumps(report, indent=1, sort_keys=True))
    assert "Traceback" not in log, log[log.index("Traceback") - 2000 :][:6000]
    assert "internal error" not in log
    assert STATS["peak_over_baseline_mib"] < MEMORY_BOUND_MIB, report
    assert STATS["http_5xx"] == 0 and STATS["ws_close_1011"] == 0, report


# -- strategies ------------------------------------------------------------------------------

_GOOD = rgb_jpeg()
IMAGES = [
    _GOOD,
    jpeg_declaring(65000, 65000),
    png_header(50000, 1),
    png_header(16_000_000, 1),
    png_header(4096, 1024, rows=1024),  # allowed (aspect 4), decodes to 12 MiB of zeros
    png_header(4096, 4096, rows=4096),  # the largest allowed frame: 48 MiB from ~50 KB
    png_header(0, 0),
    image_file("JPEG", "L"),
    image_file("GIF"),
    image_file("BMP"),
    image_file("WEBP"),
    image_file("PNG", "RGBA"),
    many_scan_jpeg(100),
    _GOOD[: len(_GOOD) // 2],  # truncated
    b"\xff\xd8\xff\xe0" + b"\x00" * 40,
    b"",
]
ints = st.one_of(
    st.integers(-(2**63), 2**64 - 1),
    st.sampled_from([0, -1, 1, 2**31, 2**62, 2**63, 2**64 - 1, 32000, 4, 16, 17]),
)
floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, 30.0, 1e6]),
)
scalars = st.one_of(
    st.none(), st.booleans(), ints, floats, st.text(max_size=40), st.binary(max_size=64)
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=10,
)
dtypes = st.sampled_from(
    ["int16", "uint16", "int32", "float32", "float64", "uint8", "bool", "object", "complex64",
     ">i2", "<U4", "V8", "", "int64"]
)  # fmt: skip
shapes = st.lists(st.integers(-2, 2**40), max_size=4) | st.lists(st.integers(0, 64), max_size=3)
nd = st.builds(lambda d, s, b: {"__nd__": [d, s, b]}, dtypes, shapes, st.binary(max_size=512))
images = st.sampled_from(IMAGES) | st.builds(
    lambda shape, dt: {"__nd__": [dt, shape, b"\0" * max(0, min(math.prod(shape), 1 << 16))]},
    st.lists(st.integers(0, 300), min_size=2, max_size=4),
    st.sampled_from(["uint8", "float32"]),
)
field = st.one_of(values, nd, images)
pcm = st.one_of(st.binary(max_size=2048), st.integers(0, 4000).map(lambda n: b"\0" * (8 * n)))


def _m(kind: st.SearchStrategy, **fields: st.SearchStrategy) -> st.SearchStrategy:
    return st.fixed_dictionaries({"type": kind}, optional={k: v | field for k, v in fields.items()})


ws_maps = st.one_of(
    _m(st.just("audio"), first_sample_index=ints, capture_time=floats, pcm=pcm, samples=nd),
    _m(st.just("frame"), capture_time=floats, jpeg=images, image=images),
    _m(st.just("act"), request_id=values, observation_time=floats),
    _m(st.just("ping"), t=values),
    _m(st.sampled_from(["hello", "bye", "launch", "", "AUDIO"]) | st.text(max_size=8)),
    st.dictionaries(st.text(max_size=8), field, max_size=5),
)
OVERSIZED = b"\x00" * (MAX_MESSAGE + 1)
ws_payloads = st.one_of(
    ws_maps.map(lambda m: ("bin", wire.pack(m))),
    values.map(lambda v: ("bin", msgpack.packb(v, use_bin_type=True))),
    st.binary(max_size=256).map(lambda b: ("bin", b)),
    st.text(max_size=64).map(lambda t: ("text", t)),
    st.sampled_from(
        [
            ("raw", ws_frame(1, b"\xff\xfe\xfd")),  # invalid UTF-8 text
            ("raw", ws_frame(2, b"unmasked", mask=False)),
            ("raw", ws_frame(3, b"reserved opcode")),
            ("raw", ws_frame(2, b"part one", fin=False) + ws_frame(0, b" and two")),
            ("raw", ws_frame(9, b"p" * 200)),  # a ping with too long a payload
            ("raw", b"\x82\xff" + b"\xff" * 8),  # a length of 2**64 - 1
            ("bin", OVERSIZED),
            ("bin", b"\x91" * 100000),  # nesting
            ("bin", b"\xc7\x01\x05x"),  # an extension type
        ]
    ),
)
hellos = st.one_of(
    st.just(hello()),
    st.just(hello(mode="tick", h=1)),
    st.just(hello(audio_dtype="uint16", mic_latency_s=0.02, channel_mask=[True] * 3 + [False])),
    st.fixed_dictionaries(
        {"type": st.just("hello")},
        optional={
            k: v | field
            for k, v in {
                "protocol": ints,
                "audio_channels": ints,
                "audio_rate_hz": ints,
                "audio_dtype": st.sampled_from(["int16", "float64", "x"]),
                "camera_rate_hz": floats,
                "mode": st.sampled_from(["tick", "request", "x"]),
                "h": ints,
                "channel_mask": values,
                "mic_latency_s": floats,
                "token": values,
                "robot_id": values,
            }.items()
        },
    ),
)


def _record_close(code: int | None, reason: str, sent_raw: bool) -> None:
    STATS[f"ws_close_{code}"] += 1
    if code is None:
        # a broken frame may end the TCP connection without a close frame; anything else must not
        assert sent_raw, "the server dropped the connection without a close frame"
        return
    assert code != 1011, reason
    assert code in DOCUMENTED_CLOSES, (code, reason)
    assert " at 0x" not in reason and "Traceback" not in reason, reason


def _valid_rounds(n: int, start: int) -> list[tuple[str, bytes]]:
    """``n`` rounds of what a robot sends (a frame, 100 ms of audio, an act), from round
    ``start`` on, so hostile messages also arrive in the middle of a live session."""
    out = []
    for k in range(start, start + n):
        t = 0.1 * k
        pcm = np.zeros((3200, 4), np.int16).tobytes()
        out += [
            ("bin", wire.pack({"type": "frame", "capture_time": t, "jpeg": _GOOD})),
            ("bin", wire.pack({"type": "audio", "first_sample_index": 3200 * k,
                               "capture_time": t, "pcm": pcm})),
            ("bin", wire.pack({"type": "act", "request_id": k, "observation_time": t + 0.05})),
        ]  # fmt: skip
    return out


@settings(
    max_examples=max(20, MESSAGES * 2 // 3 // 9),
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)
@given(
    greeting=hellos,
    header=st.sampled_from(["good", "good", "good", "none", "bad"]),
    before=st.integers(0, 3),
    messages=st.lists(ws_payloads, min_size=1, max_size=6),
    after=st.integers(0, 2),
)
@example(  # the costliest frame the limits allow, on a live session
    greeting=hello(),
    header="good",
    before=1,
    messages=[("bin", wire.pack({"type": "frame", "capture_time": 5.0, "jpeg": IMAGES[5]}))],
    after=1,
)
def test_fuzz_websocket_sessions(server, greeting, header, before, messages, after):
    headers = {"good": tuple(AUTH.items()), "none": (), "bad": (("Authorization", "Bearer x"),)}
    if header == "none":
        greeting = dict(greeting, token=TOKEN)
    sequence = _valid_rounds(before, 0) + messages + _valid_rounds(after, before)
    ws = RawWs(server.port, headers=headers[header], timeout=15)
    sent_raw = False
    try:
        ws.send(wire.pack(greeting))
        for kind, data in sequence:
            if kind == "raw":
                ws.send_raw(data)
                sent_raw = True
            else:
                ws.send(data)
        ws.send(wire.pack({"type": "bye"}))
        STATS["messages"] += len(sequence) + 2
        STATS["ws_messages"] += len(sequence) + 2
        code, reason, replies = ws.read_close()
    finally:
        ws.close()
    STATS["ws_replies"] += len(replies)
    _record_close(code, reason, sent_raw)


PATHS = ["/v1/act", "/v1/score", "/v1/score/abc", "/v1/score/abc/result", "/readyz", "/metrics",
         "/v1/model", "/healthz", "/v1/stream", "/nope", "/v1/score/" + "x" * 300,
         "/v1/score/%00", "/v1/act?x=" + "y" * 2000]  # fmt: skip


def _multipart(meta: str | bytes, frames: list, audio: bytes) -> dict:
    files = {"meta": (None, meta), "audio": ("a.pcm", audio, "application/octet-stream")}
    for i, f in enumerate(frames):
        files[f"frame{i}"] = (f"f{i}", f if isinstance(f, bytes) else b"x", "image/jpeg")
    return files


json_texts = st.one_of(
    values.map(lambda v: json.dumps(v, default=repr)),
    st.sampled_from(
        ["[" * 60000, "{" * 30 + "}" * 30, '{"a": ' + "1" * 5000 + "}", '{"a": NaN}',
         '{"episodes": ["../../etc/passwd"]}', '{"episodes": ["/etc/passwd"]}',
         '{"episodes": ["ep_0000.h5"], "stride": 3}', '{"episodes": ["ep_0000.h5\\u0000"]}',
         '{"episodes": []}', '{"episodes": ["ep_0000.h5"], "stride": 1e300}', "\xff\xfe", ""]
    ),
)  # fmt: skip
meta_texts = st.one_of(
    json_texts,
    st.fixed_dictionaries(
        {"audio_rate_hz": ints | st.just(32000), "audio_channels": ints | st.just(4),
         "audio_dtype": st.sampled_from(["int16", "float32", "x"])},
        optional={"frame_shape": values, "channel_mask": values, "audio_end_sample": ints,
                  "observation_time": floats, "request_id": values},
    ).map(lambda m: json.dumps(m, default=repr)),
)  # fmt: skip
_VALID_ACT = {"audio": np.zeros((3200, 4), np.int16), "audio_rate_hz": 32000, "frames": [_GOOD] * 4}
act_maps = st.builds(
    lambda key, value: {**_VALID_ACT, key: value},
    st.sampled_from(["audio", "audio_rate_hz", "frames", "pcm", "channel_mask", "audio_end_sample",
                     "observation_time", "request_id", "extra"]),
    field | st.lists(images, min_size=4, max_size=4),
) | st.fixed_dictionaries(
    {"audio_rate_hz": ints | st.just(32000)},
    optional={"audio": nd | st.just(np.zeros((3200, 4), np.int16)), "pcm": pcm,
              "audio_channels": ints, "audio_dtype": st.sampled_from(["int16", "x"]),
              "frames": st.lists(images, max_size=5) | st.just([_GOOD] * 4) | values,
              "channel_mask": values, "audio_end_sample": ints, "observation_time": floats,
              "request_id": values},
)  # fmt: skip
requests = st.one_of(
    st.tuples(st.just("msgpack"), act_maps),
    st.tuples(st.just("multipart"), st.tuples(meta_texts, st.lists(images, max_size=5), pcm)),
    st.tuples(st.just("json"), json_texts),
    st.tuples(st.just("bytes"), st.binary(max_size=512)),
    st.tuples(st.just("raw"), st.sampled_from(
        [b"GARBAGE\r\n\r\n", b"GET / HTTP/9.9\r\n\r\n",
         b"GET /healthz HTTP/1.1\r\n" + b"X: y\r\n" * 200 + b"\r\n",
         b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: -5\r\n\r\n",
         b"POST /v1/act HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n",
         b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n" * 5, b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc"]
    )),
)  # fmt: skip

_client: list[httpx.Client] = []


def _http(server: ServerProcess) -> httpx.Client:
    if not _client:
        _client.append(httpx.Client(base_url=server.url, timeout=30))
    return _client[0]


@settings(
    max_examples=max(20, MESSAGES // 3),
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)
@given(
    method=st.sampled_from(["POST", "POST", "POST", "GET", "PUT", "DELETE", "HEAD", "OPTIONS"]),
    path=st.sampled_from(PATHS),
    auth=st.sampled_from(["good", "good", "good", "none", "bad"]),
    content_type=st.sampled_from(
        ["application/msgpack", "application/json", "multipart/form-data", "text/plain", None]
    ),
    request=requests,
)
@example(  # four of the costliest frames the limits allow in one request
    method="POST",
    path="/v1/act",
    auth="good",
    content_type=None,
    request=("msgpack", {**_VALID_ACT, "frames": [IMAGES[5]] * 4}),
)
def test_fuzz_http_requests(server, method, path, auth, content_type, request):
    STATS["messages"] += 1
    STATS["http_requests"] += 1
    kind, body = request
    if kind == "raw":
        with socket.create_connection(("127.0.0.1", server.port), timeout=15) as s:
            s.sendall(body)
            s.shutdown(socket.SHUT_WR)
            head = s.recv(64)
        status = int(head.split()[1]) if head.startswith(b"HTTP/1.1 ") else 0
        STATS[f"http_{status // 100}xx"] += 1
        assert status < 500, head
        return
    headers = {"good": AUTH, "none": {}, "bad": {"Authorization": "Bearer nope"}}[auth].copy()
    kw: dict = {}
    if kind == "msgpack":
        try:
            kw["content"] = wire.pack(body)
        except wire.WireError:
            kw["content"] = b"\xc1"
        headers["content-type"] = content_type or "application/msgpack"
    elif kind == "multipart":
        meta, frames, audio = body
        kw["files"] = _multipart(meta, frames, audio)
    elif kind == "json":
        kw["content"] = body.encode("utf-8", "surrogatepass")
        headers["content-type"] = content_type or "application/json"
    else:
        kw["content"] = body
        if content_type:
            headers["content-type"] = content_type
    try:
        r = _http(server).request(method, path, headers=headers, **kw)
    except httpx.TransportError as exc:
        # the server may close a connection on a protocol violation; a dead server fails below
        STATS["http_transport_error"] += 1
        assert server.alive(), exc
        _client.clear()
        return
    STATS[f"http_{r.status_code // 100}xx"] += 1
    assert r.status_code < 500, (method, path, r.status_code, r.text[:500])
    if r.status_code >= 400 and method != "HEAD":
        err = r.json()["error"]
        assert " at 0x" not in err["message"] and "Traceback" not in err["message"], err
