"""Contract benchmark: what a typed wire message costs, pydantic v2 vs msgspec, one process.

For a real ``chunk`` (the msgpack bytes the server sends: H = 8 float32 actions, 4 frame
times, the timings) and a ``hello``, each candidate decodes the bytes, validates every field
(types, bounds, finite floats, the actions' shape) and encodes the message again:

- ``pydantic``: ``ht_service.wire.unpack`` -> ``client.contract.Chunk.model_validate`` ->
  ``model_dump`` -> ``wire.pack`` (what the server and the robot side do);
- ``msgspec``: ``msgspec.msgpack.Decoder(type=...)`` straight into a ``msgspec.Struct`` with the
  same fields and bounds (a ``dec_hook`` for the nd arrays, ``__post_init__`` for the checks
  msgspec has no constraint for) -> ``Encoder(enc_hook=...)``;
- ``untyped``: ``wire.unpack`` -> ``wire.pack`` of the plain dict, no validation (the protocol
  before the contract: the floor).

The candidates run interleaved (``ht_service.bench.timing``). Prints microseconds per round
trip and the ratios; ``--json`` prints one JSON object. msgspec is optional
(``pip install msgspec``): without it only pydantic and the floor are timed.
"""

import argparse
import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Annotated, Any, Literal

import numpy as np

from client import contract
from ht_service import wire
from ht_service.bench.timing import time_interleaved


def chunk_bytes() -> bytes:
    """A chunk as the server sends it (server/stream.py builds it the same way)."""
    rng = np.random.default_rng(0)
    chunk = contract.Chunk(
        request_id=17,
        tick=None,
        observation_time=2.0,
        actions=(rng.standard_normal((8, 6)) * 1e-3).astype(np.float32),
        horizon=8,
        h=2,
        control_dt_s=1 / 30,
        audio_end_sample=65728,
        audio_end_time=2.02,
        audio_wanted_end_sample=65728,
        audio_real_fraction=1.0,
        audio_gap_fraction=0.0,
        frame_times=[0.49, 0.99, 1.49, 1.99],
        skipped_ticks=0,
        timings={
            k: 1.0
            for k in (
                "decode_ms",
                "vision_ms",
                "frontend_ms",
                "audio_ms",
                "head_ms",
                "frames_cached",
                "select_ms",
                "audio_wait_ms",
                "wait_ms",
                "queue_ms",
                "compute_ms",
                "total_ms",
            )
        },
        server_time=time.time(),
    )
    return wire.pack(chunk.model_dump())


def hello_bytes() -> bytes:
    hello = contract.Hello(
        protocol=contract.PROTOCOL_VERSION,
        audio_channels=4,
        audio_rate_hz=32000,
        audio_dtype="uint16",
        camera_rate_hz=30.0,
        channel_mask=[True, True, True, False],
        mode="request",
        robot_id="franka-1",
        mic_latency_s=0.02,
    )
    return wire.pack(hello.model_dump(exclude_none=True))


def _msgspec_codecs() -> dict[str, tuple[Callable[[bytes], Any], Callable[[Any], bytes]]] | None:
    """msgspec Structs mirroring client.contract.Chunk and Hello (same fields and bounds)."""
    try:
        import msgspec
    except ImportError:
        return None
    from msgspec import Meta

    c = contract

    def dec_hook(typ: type, obj: Any) -> Any:
        if typ is np.ndarray:
            if not isinstance(obj, dict) or list(obj) != [wire.ND_KEY]:
                raise msgspec.ValidationError("expected an nd array")
            return wire._decode_array(obj[wire.ND_KEY])  # the wire's own nd checks
        raise NotImplementedError(typ)

    def enc_hook(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            return {wire.ND_KEY: [obj.dtype.name, list(obj.shape), obj.tobytes()]}
        raise NotImplementedError(type(obj))

    def finite(*values: float | None) -> None:
        for v in values:
            if v is not None and not math.isfinite(v):
                raise msgspec.ValidationError("a float is not finite")

    class ChunkS(msgspec.Struct):
        type: Literal["chunk"]
        observation_time: float
        actions: np.ndarray
        request_id: int | str | None = None
        tick: Annotated[int, Meta(ge=0)] | None = None
        horizon: Annotated[int, Meta(ge=1)] | None = None
        h: Annotated[int, Meta(ge=1)] | None = None
        control_dt_s: Annotated[float, Meta(gt=0)] | None = None
        audio_end_sample: int | None = None
        audio_end_time: float | None = None
        audio_wanted_end_sample: int | None = None
        audio_real_fraction: Annotated[float, Meta(ge=0.0, le=1.0)] | None = None
        audio_gap_fraction: Annotated[float, Meta(ge=0.0, le=1.0)] | None = None
        frame_times: list[float] | None = None
        skipped_ticks: Annotated[int, Meta(ge=0)] = 0
        timings: dict[str, float] = {}  # msgspec copies mutable defaults
        server_time: float | None = None

        def __post_init__(self) -> None:
            a = self.actions
            if a.ndim != 2 or a.shape[1] != 6 or a.dtype.kind != "f":
                raise msgspec.ValidationError("actions must be a float (H, 6) array")
            if not np.all(np.isfinite(a)):
                raise msgspec.ValidationError("actions hold NaN or infinite values")
            if self.horizon is not None and a.shape[0] != self.horizon:
                raise msgspec.ValidationError("actions rows differ from the horizon")
            if isinstance(self.request_id, str) and len(self.request_id) > c.MAX_ID_CHARS:
                raise msgspec.ValidationError("request_id too long")
            finite(self.observation_time, self.audio_end_time, self.server_time)
            finite(*(self.frame_times or ()), *self.timings.values())

    class HelloS(msgspec.Struct):
        type: Literal["hello"]
        protocol: Literal[1]
        audio_channels: Annotated[int, Meta(ge=c.MIN_CHANNELS, le=c.MAX_CHANNELS)]
        audio_rate_hz: Annotated[int, Meta(ge=c.MIN_AUDIO_RATE_HZ, le=c.MAX_AUDIO_RATE_HZ)]
        audio_dtype: Literal["int16", "uint16", "int32", "float32"]
        camera_rate_hz: Annotated[float, Meta(ge=c.MIN_CAMERA_RATE_HZ, le=c.MAX_CAMERA_RATE_HZ)]
        channel_mask: list[bool] | None = None
        mode: Literal["request", "tick"] = "request"
        h: int | None = None
        robot_id: Annotated[str, Meta(max_length=c.MAX_ID_CHARS)] | None = None
        mic_latency_s: Annotated[float, Meta(ge=0.0, le=c.MAX_MIC_LATENCY_S)] | None = None
        token: str | None = None

        def __post_init__(self) -> None:
            finite(self.camera_rate_hz, self.mic_latency_s)
            mask = self.channel_mask
            if mask is not None and (len(mask) != self.audio_channels or not any(mask)):
                raise msgspec.ValidationError("bad channel_mask")

    enc = msgspec.msgpack.Encoder(enc_hook=enc_hook)
    chunk_dec = msgspec.msgpack.Decoder(ChunkS, dec_hook=dec_hook)
    hello_dec = msgspec.msgpack.Decoder(HelloS, dec_hook=dec_hook)
    return {"chunk": (chunk_dec.decode, enc.encode), "hello": (hello_dec.decode, enc.encode)}


def run(reps: int = 3000) -> dict[str, Any]:
    messages = {"chunk": (chunk_bytes(), contract.Chunk), "hello": (hello_bytes(), contract.Hello)}
    ms = _msgspec_codecs()
    result: dict[str, Any] = {
        "reps": reps,
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
        "python": platform.python_version(),
        "libraries": _versions(),
        "messages": {},
    }
    for name, (data, model) in messages.items():

        def pyd(data: bytes = data, model: type = model) -> bytes:
            return wire.pack(model.model_validate(wire.unpack(data)).model_dump())

        def untyped(data: bytes = data) -> bytes:
            return wire.pack(wire.unpack(data))

        fns: dict[str, Callable[[], Any]] = {"pydantic": pyd, "untyped": untyped}
        if ms is not None:
            decode, encode = ms[name]

            def msgs(data: bytes = data, decode: Any = decode, encode: Any = encode) -> bytes:
                return encode(decode(data))

            fns["msgspec"] = msgs
            # the same message either way (msgspec's map order and float width may differ)
            assert wire.unpack(msgs()).keys() >= {"type"}
        times = time_interleaved(fns, reps, warmup=50)
        med = {k: statistics.median(v) * 1e3 for k, v in times.items()}  # microseconds
        entry: dict[str, Any] = {"bytes": len(data), "median_us": med}
        entry["pydantic_over_untyped"] = med["pydantic"] / med["untyped"]
        if "msgspec" in med:
            entry["pydantic_over_msgspec"] = med["pydantic"] / med["msgspec"]
            entry["msgspec_over_untyped"] = med["msgspec"] / med["untyped"]
        result["messages"][name] = entry
    return result


def _versions() -> dict[str, str | None]:
    import msgpack
    import pydantic

    out: dict[str, str | None] = {"pydantic": pydantic.VERSION, "msgpack": msgpack.version}
    try:
        import msgspec

        out["msgspec"] = msgspec.__version__
    except ImportError:
        out["msgspec"] = None
    out["msgpack"] = ".".join(map(str, msgpack.version))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ht_service.bench contract",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--reps", type=int, default=3000, help="round trips per candidate")
    args = parser.parse_args(argv)
    r = run(args.reps)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"contract round trip (decode + validate + encode), {r['machine']}, {r['libraries']}")
    for name, e in r["messages"].items():
        med = e["median_us"]
        line = ", ".join(f"{k} {v:.1f} us" for k, v in med.items())
        print(f"  {name} ({e['bytes']} B): {line}")
        ratios = f"    pydantic / untyped {e['pydantic_over_untyped']:.2f}x"
        if "pydantic_over_msgspec" in e:
            ratios += (
                f", pydantic / msgspec {e['pydantic_over_msgspec']:.2f}x, "
                f"msgspec / untyped {e['msgspec_over_untyped']:.2f}x"
            )
        print(ratios)
    return 0
