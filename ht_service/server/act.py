"""``POST /v1/act``: single-shot inference over HTTP (msgpack or multipart; docs/protocol.md §4)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from starlette.datastructures import UploadFile
from starlette.requests import ClientDisconnect

from client import contract
from client.contract import MAX_META_BYTES, MSGPACK_TYPES
from ht_service import wire
from ht_service.server.deps import Authorized, State
from ht_service.server.errors import ERROR_RESPONSES, ApiError
from ht_service.server.inputs import (
    InputError,
    audio_from_pcm,
    check_audio_array,
    check_channel_mask,
    check_image,
    decode_image,
    frames_list,
    shown,
    validated,
)
from ht_service.server.pool import PoolBusy

__all__ = ["limited_request", "read_body", "router"]


def _content_length(request: Request) -> int | None:
    raw = request.headers.get("content-length")
    if raw is None:
        return None
    try:
        return int(raw)
    except ValueError:
        raise ApiError(
            400, "bad_request", f"Content-Length {shown(raw)} is not an integer"
        ) from None


def limited_request(request: Request, limit: int) -> Request:
    """A copy of ``request`` whose body stream raises 413 past ``limit`` bytes (checked from
    Content-Length up front, and while reading for chunked bodies)."""
    length = _content_length(request)
    if length is not None and length > limit:
        raise ApiError(413, "too_large", f"request body of {length} bytes exceeds {limit}")
    seen = 0
    receive = request.receive

    async def limited_receive() -> Any:
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                raise ApiError(413, "too_large", f"request body exceeds {limit} bytes")
        return message

    return Request(request.scope, limited_receive)


async def read_body(request: Request, limit: int) -> bytes:
    return await limited_request(request, limit).body()


def _media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def _parse_msgpack(body: bytes, limit: int, max_pixels: Any, n_frames: int) -> dict[str, Any]:
    try:
        msg = wire.unpack(body, max_bytes=limit)
    except wire.MessageTooLarge as exc:
        raise ApiError(413, "too_large", str(exc)) from None
    except wire.WireError as exc:
        raise ApiError(400, "bad_msgpack", str(exc)) from None
    if not isinstance(msg, dict):
        raise ApiError(400, "bad_message", "the body must be a msgpack map")
    req = validated(contract.ActRequest, msg)
    samples = None
    if req.pcm is not None:
        assert req.audio_channels is not None and req.audio_dtype is not None
        samples = audio_from_pcm(req.pcm, req.audio_channels, req.audio_dtype)
    elif req.audio is not None:
        samples = check_audio_array(req.audio, None, None)
    frames = frames_list(req.frames, n_frames, max_pixels)
    mask = None
    if req.channel_mask is not None:
        if samples is None:
            raise InputError("channel_mask", "given without audio")
        mask = check_channel_mask(req.channel_mask, samples.shape[1])
    return _parsed(req, samples, req.audio_rate_hz, frames, mask)


def _parsed(
    meta: contract.ActRequest | contract.ActMeta,
    samples: np.ndarray | None,
    rate: int,
    frames: list[Any],
    mask: Any,
) -> dict[str, Any]:
    """The parsed request both body forms (msgpack, multipart) come to; ``meta`` holds the
    optional fields (``audio_end_sample``, ``observation_time``, ``request_id``)."""
    return {
        "samples": _cut_audio(samples, meta.audio_end_sample),
        "rate": rate,
        "frames": frames,
        "channel_mask": mask,
        "observation_time": meta.observation_time,
        "request_id": meta.request_id,
    }


def _cut_audio(samples: np.ndarray | None, end: int | None) -> np.ndarray | None:
    """Apply the optional ``audio_end_sample``: the window ends there (exclusive) in the sent
    audio instead of at its last sample, so a client may send audio captured after the frame
    and still get the window training uses (ending at the frame's capture time + mic latency)."""
    if end is None:
        return samples
    if samples is None:
        raise InputError("audio_end_sample", "given without audio")
    n = int(samples.shape[0])
    if not 1 <= end <= max(1, n):
        raise InputError(
            "audio_end_sample", f"must be in 1..{max(1, n)}, got {end}", 422, "invalid_value"
        )
    return samples[:end]


async def _parse_multipart(
    request: Request, limit: int, max_pixels: Any, n_frames: int
) -> dict[str, Any]:
    try:
        form = await limited_request(request, limit).form(
            max_files=n_frames + 1, max_fields=4, max_part_size=MAX_META_BYTES
        )
    except (ApiError, ClientDisconnect):
        raise
    except Exception as exc:  # starlette raises MultiPartException / HTTPException variants
        detail = getattr(exc, "message", None) or getattr(exc, "detail", None) or str(exc)
        raise ApiError(400, "bad_message", f"unreadable multipart body: {detail}") from None
    meta_raw = form.get("meta")
    if meta_raw is None:
        raise InputError("meta", "the 'meta' part (a JSON object) is required")
    if isinstance(meta_raw, UploadFile):
        if (meta_raw.size or 0) > MAX_META_BYTES:
            raise ApiError(413, "too_large", f"meta: over {MAX_META_BYTES} bytes of JSON", "meta")
        meta_raw = await meta_raw.read()
    try:
        meta_obj = wire.loads_json(meta_raw)
    except wire.WireError as exc:
        raise ApiError(400, "bad_json", f"meta: {exc}", "meta") from None
    if not isinstance(meta_obj, dict):
        raise InputError("meta", "must be a JSON object")
    meta = validated(contract.ActMeta, meta_obj)
    rate, channels, dtype = meta.audio_rate_hz, meta.audio_channels, meta.audio_dtype
    audio_part = form.get("audio")
    samples = None
    if audio_part is not None:
        pcm = await audio_part.read() if isinstance(audio_part, UploadFile) else audio_part.encode()
        samples = audio_from_pcm(pcm, channels, dtype, "audio")
    frame_shape = meta.frame_shape
    frames = []
    for i in range(n_frames):
        part = form.get(f"frame{i}")
        if not isinstance(part, UploadFile):
            raise InputError(f"frame{i}", "file part is required (oldest frame first)")
        data = await part.read()
        if (part.content_type or "").lower() == "application/octet-stream" and frame_shape:
            if (
                not isinstance(frame_shape, list)
                or len(frame_shape) != 3
                or frame_shape[2] != 3
                or not all(isinstance(x, int) and x > 0 for x in frame_shape)
            ):
                raise InputError("frame_shape", f"must be [H, W, 3], got {shown(frame_shape)}")
            h, w, _ = frame_shape
            if len(data) != h * w * 3:
                raise InputError(
                    f"frame{i}", f"has {len(data)} bytes, [{h}, {w}, 3] needs {h * w * 3}"
                )
            arr = np.frombuffer(data, np.uint8).reshape(h, w, 3)
            frames.append(decode_image(arr, max_pixels, f"frame{i}"))
        else:
            frames.append(check_image(data, max_pixels, f"frame{i}"))
    mask = None if meta.channel_mask is None else check_channel_mask(meta.channel_mask, channels)
    return _parsed(meta, samples, rate, frames, mask)


def _float_or_none(v: Any) -> float | None:
    return None if v is None else float(v)


def _wants_msgpack(accept: str, media: str) -> bool:
    """msgpack if Accept names it; JSON if Accept names JSON; else the request's own type."""
    a = accept.lower()
    if any(t in a for t in MSGPACK_TYPES):
        return True
    if "application/json" in a:
        return False
    return media in MSGPACK_TYPES


def _multipart_schema() -> dict[str, Any]:
    frames = {f"frame{i}": {"type": "string", "format": "binary"} for i in range(4)}
    return {
        "type": "object",
        "properties": {
            "meta": contract.ActMeta.model_json_schema(),
            "audio": {"type": "string", "format": "binary", "description": "interleaved PCM"},
            **frames,
        },
        "required": ["meta", *frames],
    }


#: the two body forms of POST /v1/act, for the OpenAPI document (the route reads the body
#: itself: bounded size, the wire's msgpack decoder, the frames checked from their headers)
ACT_OPENAPI: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            contract.MSGPACK_MEDIA_TYPE: {"schema": contract.ActRequest.model_json_schema()},
            "multipart/form-data": {
                "schema": _multipart_schema(),
                "encoding": {"meta": {"contentType": "application/json"}},
            },
        },
    }
}

router = APIRouter(tags=["act"], dependencies=Authorized)


@router.post(
    "/v1/act",
    response_model=contract.ActResponse,
    openapi_extra=ACT_OPENAPI,
    responses={
        200: {
            "content": {
                contract.MSGPACK_MEDIA_TYPE: {
                    "schema": {"$ref": "#/components/schemas/ActResponse"}
                }
            },
            "description": "the chunk: msgpack (actions an nd array) when the request's Accept "
            "names msgpack or it was msgpack without Accept; else JSON",
        },
        **ERROR_RESPONSES,
    },
)
async def act(request: Request, state: State) -> Response:
    """Single-shot inference: 4 frames and the audio window -> one chunk of actions."""
    settings = state.settings
    received = time.perf_counter()
    policy = state.policy
    if policy is None or not state.ready:
        raise ApiError(503, "not_ready", f"server not ready: {state.not_ready_reason}")
    media = _media_type(request)
    n_frames = len(policy.frame_offsets)
    try:
        if media in MSGPACK_TYPES:
            body = await read_body(request, settings.max_message_bytes)
            parsed = _parse_msgpack(
                body, settings.max_message_bytes, settings.image_limits, n_frames
            )
        elif media == "multipart/form-data":
            parsed = await _parse_multipart(
                request, settings.max_message_bytes, settings.image_limits, n_frames
            )
        else:
            raise ApiError(
                415,
                "unsupported_media_type",
                f"Content-Type {media or '(none)'!r}: send application/msgpack or "
                "multipart/form-data",
            )
    except InputError as exc:
        code = exc.code if exc.status != 413 else "too_large"
        raise ApiError(exc.status, code, str(exc), exc.field) from None
    if policy.uses_audio and parsed["samples"] is None:
        raise ApiError(400, "bad_audio", "audio is required by this bundle", "audio")
    if parsed["samples"] is not None and parsed["samples"].shape[0] == 0:
        raise ApiError(422, "invalid_value", "audio holds no samples", "audio")
    max_pixels = settings.image_limits

    def work() -> Any:
        t0 = time.perf_counter()
        frames = [
            decode_image(f, max_pixels, f"frames[{i}]") for i, f in enumerate(parsed["frames"])
        ]
        t_decode = (time.perf_counter() - t0) * 1e3
        res = policy.act_detailed(frames, parsed["samples"], parsed["rate"], parsed["channel_mask"])
        res.timings["decode_ms"] = res.timings.get("decode_ms", 0.0) + t_decode
        return res

    try:
        res = await state.pool.run("act", work)
    except PoolBusy as exc:
        raise ApiError(429, "busy", str(exc)) from None
    except InputError as exc:
        raise ApiError(exc.status, exc.code, str(exc), exc.field) from None
    except ValueError as exc:
        raise ApiError(422, "invalid_value", str(exc)) from None
    out = res.value
    timings = dict(out.timings)
    timings["queue_ms"] = res.queue_s * 1e3
    timings["compute_ms"] = res.compute_s * 1e3
    timings["total_ms"] = (time.perf_counter() - received) * 1e3
    actions = np.asarray(out.actions, dtype=np.float32)
    reply = contract.ActResponse(
        request_id=parsed["request_id"],
        observation_time=parsed["observation_time"],
        actions=actions,
        horizon=policy.horizon,
        h=policy.default_h,
        control_dt_s=1.0 / policy.control_rate_hz,
        audio_real_fraction=float(out.audio_real_fraction),
        audio_window_s=_float_or_none(policy.audio_window_s),
        # where the window ended in the sent audio (exclusive; null without audio)
        audio_end_sample=(None if parsed["samples"] is None else int(parsed["samples"].shape[0])),
        timings={k: float(v) for k, v in timings.items()},
    ).model_dump()
    if _wants_msgpack(request.headers.get("accept", ""), media):
        return Response(wire.pack(reply), media_type="application/msgpack")
    reply["actions"] = actions.tolist()
    return JSONResponse(reply)
