"""The contract between the policy server and the robot side: every wire message, limit and
convention, defined once (docs/protocol.md, docs/bundle.md).

Both sides import this module: the server validates what a client sends with these models (its
error messages and codes come from :func:`problem`), and the robot side (``client.stream``)
validates the ``welcome`` and every ``chunk`` with them. It imports numpy and pydantic only, so
it can travel in a small robot-side package.

The models are pydantic v2 (docs/protocol.md, *Contract*, has the measurement behind the
choice). They are strict (an int field refuses ``3.0``, ``"3"`` and ``True``; a float field
refuses NaN and infinities), and ignore unknown fields, so a newer peer may add fields. numpy
arrays travel as ``{"__nd__": [dtype, shape, bytes]}`` (the wire format) and appear in a model as
``numpy.ndarray`` values.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, NamedTuple

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainValidator,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

__all__ = [
    "ACTION_DIMS",
    "ACTION_UNITS",
    "AFFINITY_HEADER",
    "AUDIO_DTYPES",
    "BUNDLE_FORMAT",
    "FATAL_CLOSE_CODES",
    "MANIFEST_SCHEMA_VERSION",
    "MAX_CHANNELS",
    "MAX_MESSAGE_BYTES",
    "MAX_NDIM",
    "MSGPACK_MEDIA_TYPE",
    "MSGPACK_TYPES",
    "PROTOCOL_VERSION",
    "REPLICA_HEADER",
    "WIRE_DTYPES",
    "ActMessage",
    "ActMeta",
    "ActRequest",
    "ActResponse",
    "AudioMessage",
    "BundleManifest",
    "Chunk",
    "ErrorBody",
    "ErrorMessage",
    "FrameMessage",
    "Health",
    "Hello",
    "ModelInfo",
    "Problem",
    "Readiness",
    "ScoreJob",
    "ScoreRequest",
    "ScoreResult",
    "ScoreStatus",
    "Welcome",
    "problem",
]

# -- the protocol, its limits and conventions ---------------------------------------------------

#: the protocol version a ``hello`` names and a ``welcome`` and ``/v1/model`` report
PROTOCOL_VERSION = 1
#: the default largest message (a WebSocket message, a ``/v1/act`` body): HT_MAX_MESSAGE_BYTES
MAX_MESSAGE_BYTES = 4 * 1024 * 1024
#: a multipart ``/v1/act``: the most bytes of a non-file part (the ``meta`` JSON)
MAX_META_BYTES = 64 * 1024
#: ``POST /v1/score``: the largest JSON body, the most episodes of one job, the largest non-file
#: part of an upload (``stride``)
MAX_SCORE_JSON_BYTES = 1 << 20
MAX_EPISODES_PER_JOB = 10000
MAX_SCORE_FORM_FIELD_BYTES = 4096
MAX_STRIDE = 10000
#: nd arrays on the wire: at most this many dimensions, of these dtypes (always little-endian)
MAX_NDIM = 8
WIRE_DTYPES: frozenset[str] = frozenset(
    {
        "bool",
        "uint8",
        "int8",
        "uint16",
        "int16",
        "uint32",
        "int32",
        "int64",
        "float16",
        "float32",
        "float64",
    }
)
#: JSON bodies (the multipart ``meta``, ``POST /v1/score``): nesting depth, chars of a number
JSON_MAX_DEPTH = 32
JSON_MAX_NUMBER_CHARS = 64
#: the capture sample types a client may stream
AUDIO_DTYPES = ("int16", "uint16", "int32", "float32")
AudioDtype = Literal["int16", "uint16", "int32", "float32"]
MIN_AUDIO_RATE_HZ, MAX_AUDIO_RATE_HZ = 8000, 192000
MIN_CHANNELS, MAX_CHANNELS = 1, 16
MIN_CAMERA_RATE_HZ, MAX_CAMERA_RATE_HZ = 1e-3, 240.0
MAX_MIC_LATENCY_S = 1.0
#: the longest ``robot_id`` and string ``request_id``
MAX_ID_CHARS = 128
#: the largest ``first_sample_index`` of an audio block
MAX_SAMPLE_INDEX = 2**62

#: HTTP headers: the robot a WebSocket upgrade belongs to (a load balancer hashes on it, so a
#: robot's reconnects reach the same replica) and the server process that answered
AFFINITY_HEADER = "X-HT-Robot"
REPLICA_HEADER = "X-HT-Replica"
MSGPACK_MEDIA_TYPE = "application/msgpack"
MSGPACK_TYPES = (MSGPACK_MEDIA_TYPE, "application/x-msgpack", "application/vnd.msgpack")
#: close codes that mean "this client is wrong": a reconnect would be refused again
FATAL_CLOSE_CODES = frozenset({1003, 1009, 4400, 4401, 4409, 4422})

#: The action convention: each chunk row is a delta end-effector command in robot units,
#: translations in metres in the robot's base frame, rotations in radians (roll, pitch, yaw,
#: extrinsic XYZ, applied in the base frame). Row i of a chunk for observation time t is
#: commanded at t + i * control_dt_s and reached one period later.
ACTION_DIMS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw")
ACTION_UNITS = ("m", "m", "m", "rad", "rad", "rad")
ACTION_FRAME = "base"
ACTION_ROTATION = "extrinsic XYZ"

#: the bundle manifest (docs/bundle.md)
BUNDLE_FORMAT = "hearing-touch-bundle"
MANIFEST_SCHEMA_VERSION = 1
PRECISIONS = ("float32", "int8", "fp16")
#: graph role -> (input names, output names)
GRAPH_IO = {
    "vision": (("images",), ("frame_emb",)),
    "audio": (("spec",), ("audio_emb",)),
    "fusion": (("frame_emb", "audio_emb"), ("actions_norm",)),
    "fusion_vision_only": (("frame_emb",), ("actions_norm",)),
}


# -- value types ----------------------------------------------------------------------------


def shown(v: Any, limit: int = 40) -> str:
    """A peer's value for an error message: its repr when it is a short scalar, else its type
    (and length): never a long echo, never an object's repr."""
    if v is None or isinstance(v, (bool, int, float)):
        text = repr(v)
        return text if len(text) <= limit else f"an int of {len(text)} digits"
    if isinstance(v, (str, bytes)):
        return repr(v) if len(v) <= limit else f"{v[:limit]!r}... ({len(v)} long)"
    return f"a {type(v).__name__}"


def _bad(message: str) -> PydanticCustomError:
    """A malformed value (400 / close 4400)."""
    return PydanticCustomError("bad_field", message)


def _invalid(message: str) -> PydanticCustomError:
    """A well-formed value out of range (422 / close 4422)."""
    return PydanticCustomError("invalid_value", message)


ND_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "a numpy array: {'__nd__': [dtype, shape, C-order little-endian bytes]} "
    f"(msgpack only; dtypes {sorted(WIRE_DTYPES)}, at most {MAX_NDIM} dimensions)",
    "properties": {
        "__nd__": {
            "type": "array",
            "prefixItems": [
                {"type": "string", "enum": sorted(WIRE_DTYPES)},
                {"type": "array", "items": {"type": "integer", "minimum": 0}},
                {"type": "string", "format": "binary"},
            ],
        }
    },
    "required": ["__nd__"],
}


def _array(v: Any) -> np.ndarray:
    if not isinstance(v, np.ndarray):
        raise _bad(f"must be an array ({{'__nd__': ...}}), got {type(v).__name__}")
    return v


def _actions(v: Any) -> np.ndarray:
    arr = _array(v)
    if arr.ndim != 2 or arr.shape[1] != len(ACTION_DIMS) or arr.dtype.kind != "f":
        raise _bad(f"must be a float (H, 6) array, got {arr.dtype} {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise _bad("holds NaN or infinite values")
    return arr


def _request_id(v: Any) -> int | str | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, str)):
        raise _bad(f"must be an int or a string, got {type(v).__name__}")
    if isinstance(v, str) and len(v) > MAX_ID_CHARS:
        raise _bad(f"must be at most {MAX_ID_CHARS} characters, got {len(v)}")
    if isinstance(v, int) and not -(2**63) <= v < 2**63:
        raise _bad("int out of the 64-bit range")
    return v


#: an nd array (any allowed dtype and shape; the receiver checks what it needs)
NdArray = Annotated[Any, PlainValidator(_array), WithJsonSchema(ND_SCHEMA)]
#: a chunk's actions: float (H, 6), finite, robot units (nd in msgpack; nested lists in JSON)
Actions = Annotated[
    Any,
    PlainValidator(_actions),
    WithJsonSchema(
        {
            "description": "(H, 6) float32 actions in robot units, rows "
            f"{list(ACTION_DIMS)} in {list(ACTION_UNITS)}: nd in msgpack, nested lists in JSON",
            "anyOf": [
                ND_SCHEMA,
                {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
            ],
        }
    ),
]
RequestId = Annotated[
    Any,
    PlainValidator(_request_id),
    WithJsonSchema(
        {
            "anyOf": [
                {"type": "integer", "minimum": -(2**63), "maximum": 2**63 - 1},
                {"type": "string", "maxLength": MAX_ID_CHARS},
                {"type": "null"},
            ],
            "description": "echoed back unchanged",
        }
    ),
]
AudioRate = Annotated[int, Field(ge=MIN_AUDIO_RATE_HZ, le=MAX_AUDIO_RATE_HZ)]
Channels = Annotated[int, Field(ge=MIN_CHANNELS, le=MAX_CHANNELS)]


class _Model(BaseModel):
    model_config = ConfigDict(strict=True, allow_inf_nan=False, extra="ignore")


class _Message(_Model):
    """A WebSocket message: a msgpack map with a string ``type``."""

    type: str


# -- WebSocket messages, client -> server ------------------------------------------------------


class Hello(_Message):
    """The first message of a session (docs/protocol.md §5.1). Validated with the served
    bundle's numbers as context: ``{"horizon": H}`` bounds ``h``."""

    type: Literal["hello"] = "hello"
    protocol: int
    audio_channels: Channels
    audio_rate_hz: AudioRate
    audio_dtype: AudioDtype
    camera_rate_hz: float = Field(ge=MIN_CAMERA_RATE_HZ, le=MAX_CAMERA_RATE_HZ)
    channel_mask: list[bool] | None = None
    mode: Literal["request", "tick"] = "request"
    h: int | None = Field(default=None, description="actions run per chunk; 1..H (the horizon)")
    robot_id: str | None = Field(default=None, max_length=MAX_ID_CHARS)
    mic_latency_s: float | None = Field(default=None, ge=0.0, le=MAX_MIC_LATENCY_S)
    token: Any = Field(
        default=None,
        description="the bearer token, when no header carries it (a string; ignored when the "
        "server has no token)",
    )

    @field_validator("protocol", mode="before")
    @classmethod
    def _protocol(cls, v: Any) -> int:
        if not isinstance(v, int) or isinstance(v, bool) or v != PROTOCOL_VERSION:
            raise _invalid(
                f"version {shown(v)} is not supported (server speaks {PROTOCOL_VERSION})"
            )
        return v

    @field_validator("h", mode="before")
    @classmethod
    def _h(cls, v: Any, info: ValidationInfo) -> int | None:
        horizon = (info.context or {}).get("horizon")
        if v is None or horizon is None:
            return v
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= horizon:
            raise _invalid(f"must be an int in 1..{horizon} (the horizon), got {shown(v)}")
        return v

    @model_validator(mode="after")
    def _mask(self) -> Hello:
        mask = self.channel_mask
        if mask is not None:
            if len(mask) != self.audio_channels:
                raise _field_error(
                    "channel_mask",
                    _invalid(f"has {len(mask)} entries for {self.audio_channels} channels"),
                )
            if not any(mask):
                raise _field_error("channel_mask", _invalid("masks every channel"))
        return self


class AudioMessage(_Message):
    """One block of capture samples: exactly one of ``pcm`` (interleaved little-endian bytes of
    the hello's dtype) and ``samples`` (nd ``(n, C)``)."""

    type: Literal["audio"] = "audio"
    first_sample_index: int = Field(ge=0, le=MAX_SAMPLE_INDEX)
    capture_time: float
    pcm: bytes | None = None
    samples: NdArray | None = None

    @model_validator(mode="after")
    def _one_payload(self) -> AudioMessage:
        if (self.pcm is None) == (self.samples is None):
            raise _field_error("audio", _bad("give exactly one of 'pcm' and 'samples'"))
        return self


class FrameMessage(_Message):
    """One camera frame: exactly one of ``jpeg`` (an RGB JPEG or PNG file) and ``image`` (nd
    uint8 ``(H, W, 3)``)."""

    type: Literal["frame"] = "frame"
    capture_time: float
    jpeg: bytes | None = None
    image: NdArray | None = None

    @model_validator(mode="after")
    def _one_payload(self) -> FrameMessage:
        if (self.jpeg is None) == (self.image is None):
            raise _field_error("frame", _bad("give exactly one of 'jpeg' and 'image'"))
        return self


class ActMessage(_Message):
    """Ask for a chunk for ``observation_time`` (default: the newest input's time)."""

    type: Literal["act"] = "act"
    request_id: RequestId = None
    observation_time: float | None = None


class Ping(_Message):
    type: Literal["ping"] = "ping"
    t: Any = None


class Bye(_Message):
    type: Literal["bye"] = "bye"


CLIENT_MESSAGES: dict[str, type[_Message]] = {
    "hello": Hello,
    "audio": AudioMessage,
    "frame": FrameMessage,
    "act": ActMessage,
    "ping": Ping,
    "bye": Bye,
}


# -- WebSocket messages, server -> client -------------------------------------------------------


class WelcomeLimits(_Model):
    max_message_bytes: int | None = Field(default=None, ge=1)
    max_frame_pixels: int | None = Field(default=None, ge=1)
    max_audio_block_samples: int | None = Field(default=None, ge=1)


class Welcome(_Message):
    """The answer to a ``hello``: the session and the served bundle's numbers. Only ``type``,
    ``protocol`` and ``session_id`` are required of a server; what it sends is checked."""

    type: Literal["welcome"] = "welcome"
    protocol: int
    session_id: str
    bundle_id: str | None = None
    default_bundle: bool | None = None
    variant: str | None = None
    horizon: int | None = Field(default=None, ge=1)
    h: int | None = Field(default=None, ge=1)
    control_rate_hz: float | None = Field(default=None, gt=0)
    frame_offsets: list[int] | None = Field(default=None, min_length=1)
    camera_rate_hz: float | None = Field(default=None, gt=0)
    mic_latency_s: float | None = Field(default=None, ge=0.0, le=MAX_MIC_LATENCY_S)
    audio_window_s: float | None = Field(default=None, gt=0)
    uses_audio: bool | None = None
    limits: WelcomeLimits | None = None
    server_time: float | None = None

    @field_validator("protocol")
    @classmethod
    def _protocol(cls, v: int) -> int:
        if v != PROTOCOL_VERSION:
            raise _invalid(f"version {v} is not the client's ({PROTOCOL_VERSION})")
        return v

    @model_validator(mode="after")
    def _h_within_horizon(self) -> Welcome:
        if self.h is not None and self.horizon is not None and self.h > self.horizon:
            raise _field_error("h", _invalid(f"{self.h} exceeds the horizon {self.horizon}"))
        return self


class Chunk(_Message):
    """A chunk of actions answering an ``act`` (``request_id``) or a tick (``tick``)."""

    type: Literal["chunk"] = "chunk"
    request_id: RequestId = None
    tick: int | None = Field(default=None, ge=0)
    observation_time: float
    actions: Actions
    horizon: int | None = Field(default=None, ge=1)
    h: int | None = Field(default=None, ge=1)
    control_dt_s: float | None = Field(default=None, gt=0)
    audio_end_sample: int | None = None
    audio_end_time: float | None = None
    audio_wanted_end_sample: int | None = None
    audio_real_fraction: float | None = Field(default=None, ge=0.0, le=1.0)
    audio_gap_fraction: float | None = Field(default=None, ge=0.0, le=1.0)
    frame_times: list[float] | None = None
    skipped_ticks: int = Field(default=0, ge=0)
    timings: dict[str, float] = Field(default_factory=dict)
    server_time: float | None = None

    @model_validator(mode="after")
    def _rows(self) -> Chunk:
        if self.horizon is not None and self.actions.shape[0] != self.horizon:
            raise _field_error(
                "actions",
                _bad(f"has {self.actions.shape[0]} rows for the horizon {self.horizon}"),
            )
        return self


ERROR_CODES = ("no_audio", "no_frames", "superseded", "busy", "inference_failed")


class ErrorMessage(_Message):
    """A non-fatal error answering a request; the session goes on."""

    type: Literal["error"] = "error"
    code: str = Field(description=f"one of {list(ERROR_CODES)}")
    message: str
    request_id: RequestId = None


class Pong(_Message):
    type: Literal["pong"] = "pong"
    t: Any = None
    server_time: float | None = None


# -- HTTP bodies ------------------------------------------------------------------------------


class ActRequest(_Model):
    """``POST /v1/act`` as ``application/msgpack``: one of ``audio`` (nd) and ``pcm`` (bytes,
    with ``audio_channels`` and ``audio_dtype``); the frames oldest first."""

    audio_rate_hz: AudioRate
    audio: NdArray | None = None
    pcm: bytes | None = None
    audio_channels: Channels | None = None
    audio_dtype: AudioDtype | None = None
    frames: list[Any] = Field(
        description="the frames at the bundle's offsets, oldest first: each RGB JPEG/PNG bytes "
        "or nd uint8 (H, W, 3)"
    )
    channel_mask: list[bool] | None = None
    audio_end_sample: int | None = Field(default=None, ge=1)
    observation_time: float | None = None
    request_id: RequestId = None

    @model_validator(mode="before")
    @classmethod
    def _shape(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            raise _bad("the body must be a msgpack map")
        if "audio" in data and "pcm" in data:
            raise _field_error("audio", _bad("give one of 'audio' and 'pcm', not both"))
        if data.get("frames") is not None and not isinstance(data["frames"], list):
            raise _field_error("frames", _bad(f"must be a list, got {shown(data['frames'])}"))
        if "pcm" in data:
            for key in ("audio_channels", "audio_dtype"):
                if data.get(key) is None:
                    raise _field_error(key, _bad("is required"))
        return data


class ActMeta(_Model):
    """``POST /v1/act`` as ``multipart/form-data``: the ``meta`` part (JSON); the audio part
    holds interleaved little-endian PCM, the frame parts ``frame0`` .. the image files."""

    audio_rate_hz: AudioRate
    audio_channels: Channels
    audio_dtype: AudioDtype
    channel_mask: list[bool] | None = None
    audio_end_sample: int | None = Field(default=None, ge=1)
    observation_time: float | None = None
    request_id: RequestId = None
    frame_shape: Any = Field(
        default=None, description="[H, W, 3] for raw RGB frames (application/octet-stream parts)"
    )


class ActResponse(_Model):
    """The answer of ``POST /v1/act`` (JSON, or msgpack with ``actions`` an nd array)."""

    request_id: RequestId = None
    observation_time: float | None = None
    actions: Actions
    horizon: int = Field(ge=1)
    h: int = Field(ge=1)
    control_dt_s: float = Field(gt=0)
    audio_real_fraction: float = Field(ge=0.0, le=1.0)
    audio_window_s: float | None = None
    audio_end_sample: int | None = None
    timings: dict[str, float] = Field(default_factory=dict)


class ErrorDetail(_Model):
    code: str
    message: str
    field: str | None = None


class ErrorBody(_Model):
    """Every HTTP error: ``{"error": {"code", "message", "field"?}}``."""

    error: ErrorDetail


class ScoreRequest(_Model):
    """``POST /v1/score`` as JSON: episode names under the server's data root."""

    episodes: list[Any] = Field(min_length=1, max_length=MAX_EPISODES_PER_JOB)
    stride: Any = Field(default=1, description=f"score every stride-th step, 1..{MAX_STRIDE}")

    @model_validator(mode="before")
    @classmethod
    def _episodes(cls, data: Any) -> Any:
        if isinstance(data, dict):
            names = data.get("episodes")
            if not isinstance(names, list) or not names or len(names) > MAX_EPISODES_PER_JOB:
                raise _field_error("episodes", _bad("must be a non-empty list of names"))
        return data

    @field_validator("stride", mode="before")
    @classmethod
    def _stride(cls, v: Any) -> int:
        return parse_stride(v)


def parse_stride(v: Any) -> int:
    """A scoring ``stride`` (JSON int or a form field's text), 1..MAX_STRIDE."""
    if v is None or v == "":
        return 1
    try:
        s = int(v)
    except (TypeError, ValueError):
        raise _bad(f"must be an int, got {shown(v)}") from None
    if isinstance(v, bool) or not 1 <= s <= MAX_STRIDE:
        raise _invalid(f"must be in 1..{MAX_STRIDE}, got {shown(v)}")
    return s


class ScoreJob(_Model):
    """``POST /v1/score`` answers 202 with the job it queued."""

    job_id: str
    status: str
    episodes: int = Field(ge=1)


class ScoreProgress(_Model):
    episodes_done: int
    episodes_total: int
    steps_done: int
    steps_total: int
    fraction: float


JobStatusName = Literal["queued", "running", "done", "failed", "cancelled"]


class ScoreStatus(_Model):
    """``GET /v1/score/{job_id}`` (and ``DELETE``)."""

    job_id: str
    status: JobStatusName
    progress: ScoreProgress
    error: str | None = None
    summary: dict[str, Any] | None = None
    created: float
    finished: float | None = None


class ScoreEpisode(_Model):
    model_config = ConfigDict(extra="allow")
    name: str
    ok: bool
    error: str | None = None
    steps: int


class ScoreResult(_Model):
    """``GET /v1/score/{job_id}/result`` (JSON): errors per action dimension, per episode and
    per step."""

    model_config = ConfigDict(extra="allow")
    bundle_id: str
    stride: int
    dims: list[str]
    summary: dict[str, Any]
    episodes: list[ScoreEpisode]
    steps: list[dict[str, Any]] | None = None


class Health(_Model):
    """``GET /healthz``: the process's event loop runs."""

    status: Literal["ok"] = "ok"


class Readiness(_Model):
    """``GET /readyz``: 200 once the bundle is loaded and warmed up; 503 (``ready`` false, the
    ``reason``) before."""

    ready: bool
    reason: str | None = None
    bundle_id: str | None = None
    default_bundle: bool | None = None
    sessions: int | None = Field(default=None, ge=0)
    max_sessions: int | None = Field(default=None, ge=1)
    pending_connections: int | None = Field(default=None, ge=0)
    capacity: dict[str, Any] | None = Field(
        default=None, description="the admission controller's report (serving.md)"
    )


class ServingLimits(_Model):
    max_message_bytes: int
    max_upload_bytes: int
    max_frame_pixels: int
    max_frame_side: int
    max_frame_aspect: float
    max_sessions: int
    max_pending: int
    max_pending_per_peer: int
    hello_timeout_s: float
    session_idle_s: float
    header_timeout_s: float
    body_timeout_s: float
    body_min_rate: int


class ServingCompute(_Model):
    """How the server computes: the effective values, defaults resolved."""

    infer_workers: int = Field(ge=1)
    ort_threads: int = Field(ge=1)
    keep_warm: Literal["off", "sessions", "always"]
    device: str
    batch: bool = Field(description="HT_BATCH: sessions' encoder calls batched together")
    batch_max: int = Field(ge=1, description="HT_BATCH_MAX: most rows in one batched call")
    batch_wait_ms: float = Field(ge=0, description="HT_BATCH_WAIT_MS: a batch's longest wait")
    frame_skip: bool = Field(description="HT_FRAME_SKIP: frames no chunk can select are skipped")


class ServingInfo(_Model):
    bundle_id: str
    bundle_path: str
    default_bundle: bool
    default_bundle_note: str | None
    ready: bool
    replica: str = Field(description="host:pid of the process that answered")
    protocol: int
    audio_window_s: float | None
    limits: ServingLimits
    compute: ServingCompute


# -- the bundle manifest ----------------------------------------------------------------------


class Normalization(_Model):
    model_config = ConfigDict(extra="allow")
    mean: list[float]
    std: list[float]

    @field_validator("std")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if not all(x > 0 for x in v):
            raise _invalid("must be positive")
        return v


class ImageSpec(_Model):
    model_config = ConfigDict(extra="allow")
    resize_short: int = Field(ge=1)
    crop: int = Field(ge=1)


class ManifestFile(_Model):
    model_config = ConfigDict(extra="allow")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int | None = Field(default=None, ge=0)


class GraphIO(_Model):
    model_config = ConfigDict(extra="allow")
    name: str
    dtype: str | None = None
    shape: list[Any] | None = None


class ManifestGraph(_Model):
    model_config = ConfigDict(extra="allow")
    file: str
    inputs: list[GraphIO]
    outputs: list[GraphIO]


class Precision(_Model):
    model_config = ConfigDict(extra="allow")
    mode: Literal["float32", "int8", "fp16"]


class BundleManifest(_Model):
    """``manifest.json`` of a model bundle (docs/bundle.md), schema version 1. Keys beyond
    these (``created_unix_s``, ``weights``, and what a later exporter adds) are kept."""

    model_config = ConfigDict(extra="allow", protected_namespaces=(), populate_by_name=True)
    schema_version: int
    format: str
    variant: str
    model_config_: dict[str, Any] = Field(alias="model_config")
    frontend: dict[str, Any]
    image: ImageSpec
    frame_offsets: list[int] = Field(min_length=1)
    horizon: int = Field(ge=1)
    default_h: int = Field(ge=1)
    control_rate_hz: float = Field(gt=0)
    camera_rate_hz: float = Field(gt=0)
    vision_dim: int = Field(ge=1)
    audio_dim: int | None
    action_dims: list[str]
    action_normalization: Normalization
    audio_normalization: Normalization | None
    training: dict[str, Any]
    export: dict[str, Any]
    files: dict[str, ManifestFile] = Field(min_length=1)
    graphs: dict[str, ManifestGraph]
    precision: Precision | None = None

    @field_validator("format", mode="before")
    @classmethod
    def _format(cls, v: Any) -> str:
        if v != BUNDLE_FORMAT:
            raise _invalid(f"is {shown(v)}, expected {BUNDLE_FORMAT!r}")
        return v

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version(cls, v: Any) -> int:
        if v != MANIFEST_SCHEMA_VERSION or isinstance(v, bool):
            raise _invalid(
                f"{shown(v)} is not supported (this server reads {MANIFEST_SCHEMA_VERSION})"
            )
        return v

    @field_validator("action_dims")
    @classmethod
    def _dims(cls, v: list[str]) -> list[str]:
        if list(v) != list(ACTION_DIMS):
            raise _invalid(f"must be {list(ACTION_DIMS)}, got {v!r}")
        return v

    @field_validator("files")
    @classmethod
    def _names(cls, v: dict[str, Any]) -> dict[str, Any]:
        for name in v:
            if "/" in name or "\\" in name or name.startswith("."):
                raise _invalid(f"file name {name!r} must be a plain file name in the bundle")
        return v

    @property
    def uses_audio(self) -> bool:
        return self.variant != "vision_only"

    @model_validator(mode="after")
    def _consistent(self) -> BundleManifest:
        if self.default_h > self.horizon:
            raise _field_error(
                "default_h", _invalid(f"{self.default_h} exceeds horizon {self.horizon}")
            )
        off = self.frame_offsets
        if sorted(off) != off or off[-1] > 0:
            raise _field_error("frame_offsets", _invalid(f"must be ascending and <= 0, got {off}"))
        if len(self.action_normalization.mean) != 6 or len(self.action_normalization.std) != 6:
            raise _field_error("action_normalization", _invalid("mean and std need 6 values"))
        if self.uses_audio and self.audio_dim is None:
            raise _field_error(
                "audio_dim", _invalid(f"must be a positive int for variant {self.variant!r}")
            )
        if self.audio_dim is not None and (not self.uses_audio or self.audio_dim < 1):
            raise _field_error(
                "audio_dim",
                _invalid("must be null for a vision_only bundle")
                if not self.uses_audio
                else _invalid(f"must be a positive int for variant {self.variant!r}"),
            )
        needed = ["vision", "fusion"] + (["audio"] if self.uses_audio else [])
        for role in needed:
            g = self.graphs.get(role)
            if g is None:
                raise _field_error(
                    "graphs", _invalid(f"is missing {role!r} (variant {self.variant!r})")
                )
            if g.file not in self.files:
                raise _field_error(
                    "graphs", _invalid(f"[{role!r}].file {g.file!r} is not listed in files")
                )
            io_role = "fusion_vision_only" if role == "fusion" and not self.uses_audio else role
            want_in, want_out = GRAPH_IO[io_role]
            got_in = tuple(io.name for io in g.inputs)
            got_out = tuple(io.name for io in g.outputs)
            if got_in != want_in or got_out != want_out:
                raise _field_error(
                    "graphs",
                    _invalid(
                        f"[{role!r}] has inputs {got_in} / outputs {got_out}, "
                        f"expected {want_in} / {want_out}"
                    ),
                )
        return self


class ModelInfo(BundleManifest):
    """``GET /v1/model``: the bundle's manifest (every key of it; ``weights`` derived for
    bundles that predate it) plus ``serving``."""

    serving: ServingInfo
    weights: dict[str, Any] | None = None


# -- errors -----------------------------------------------------------------------------------


class _FieldError(ValueError):
    """A model-level check that blames one field (turned into that field's error by
    :func:`problem`)."""

    def __init__(self, field: str, error: PydanticCustomError) -> None:
        super().__init__(error.message())
        self.field = field
        self.error = error


def _field_error(field: str, error: PydanticCustomError) -> _FieldError:
    return _FieldError(field, error)


class Problem(NamedTuple):
    """The first thing wrong with a message: the field (dotted path), a message naming the
    problem and the limit, and whether the value was well-formed but out of range
    (``invalid``: 422 / close 4422) rather than malformed (400 / close 4400)."""

    field: str
    message: str
    invalid: bool


def _bounds(model: type[BaseModel] | None, name: str) -> tuple[Any, Any, bool, bool]:
    """A field's bounds from its metadata: (low, high, low is strict, high is strict)."""
    field = None if model is None else model.model_fields.get(name)
    lo = hi = None
    lo_strict = hi_strict = False
    for m in [] if field is None else field.metadata:
        if getattr(m, "ge", None) is not None:
            lo, lo_strict = m.ge, False
        if getattr(m, "gt", None) is not None:
            lo, lo_strict = m.gt, True
        if getattr(m, "le", None) is not None:
            hi, hi_strict = m.le, False
        if getattr(m, "lt", None) is not None:
            hi, hi_strict = m.lt, True
    return lo, hi, lo_strict, hi_strict


def _range_text(lo: Any, hi: Any, lo_strict: bool, hi_strict: bool, got: Any) -> str:
    if lo is not None and hi is not None and not lo_strict and not hi_strict:
        return f"must be in {lo}..{hi}, got {got}"
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_strict else '>='} {lo}")
    if hi is not None:
        parts.append(f"{'<' if hi_strict else '<='} {hi}")
    return f"must be {' and '.join(parts) or 'in range'}, got {got}"


def problem(exc: ValidationError, model: type[BaseModel] | None = None) -> Problem:
    """The first error of a validation as a :class:`Problem`, in the project's words (the
    field, the expected type or range, the value): no pydantic jargon reaches a client."""
    errors = exc.errors(include_url=False)
    if not errors:
        return Problem("message", "is invalid", False)
    err = errors[0]
    loc = [x for x in err.get("loc", ()) if x not in ("body", "query")]
    kind = err["type"]
    value = err.get("input")
    ctx = err.get("ctx") or {}
    cause = ctx.get("error")
    if isinstance(cause, _FieldError):
        invalid = cause.error.type == "invalid_value"
        return Problem(cause.field, cause.error.message(), invalid)
    name = str(loc[0]) if loc else "message"
    field = name + "".join(f"[{x}]" if isinstance(x, int) else f".{x}" for x in loc[1:])
    if kind in ("bad_field", "invalid_value"):
        return Problem(field, err["msg"], kind == "invalid_value")
    if kind == "missing":
        return Problem(field, "is required", False)
    if kind in ("int_type", "int_from_float", "int_parsing"):
        return Problem(field, f"must be an int, got {type(value).__name__}", False)
    if kind in ("float_type", "float_parsing"):
        return Problem(field, f"must be a number, got {type(value).__name__}", False)
    if kind == "finite_number":
        return Problem(field, f"must be finite, got {float(value)}", True)
    if kind in ("greater_than_equal", "less_than_equal", "greater_than", "less_than"):
        bounds = _bounds(model, name) if len(loc) == 1 else (None, None, False, False)
        if bounds[0] is None and bounds[1] is None:
            lo = ctx.get("ge", ctx.get("gt"))
            hi = ctx.get("le", ctx.get("lt"))
            bounds = (lo, hi, "gt" in ctx, "lt" in ctx)
        return Problem(field, _range_text(*bounds, value), True)
    if kind == "literal_error":
        expected = [x.strip().strip("'") for x in str(ctx.get("expected", "")).split(" or ")]
        expected = [y.strip().strip("'") for x in expected for y in x.split(",")]
        return Problem(field, f"must be one of {expected}, got {shown(value)}", True)
    if kind == "bool_type":
        where = f" (item {loc[-1]})" if isinstance(loc[-1] if loc else None, int) else ""
        return Problem(name, f"must be a list of booleans{where}", False)
    if kind in ("string_type", "bytes_type", "list_type", "dict_type", "model_type"):
        what = {
            "string_type": "a string",
            "bytes_type": "bytes",
            "list_type": "a list",
            "dict_type": "a map",
            "model_type": "a map",
        }[kind]
        return Problem(field, f"must be {what}, got {type(value).__name__}", False)
    if kind in ("string_too_long", "too_long"):
        limit = ctx.get("max_length")
        what = "characters" if kind == "string_too_long" else "items"
        return Problem(field, f"must be at most {limit} {what}, got {_len(value)}", False)
    if kind == "too_short":
        return Problem(field, f"must hold at least {ctx.get('min_length')} items", True)
    if kind == "string_pattern_mismatch":
        return Problem(field, "is not of the expected form", False)
    if kind == "value_error" and cause is not None:
        return Problem(field, str(cause), True)
    return Problem(field, str(err.get("msg", "is invalid")), False)


def _len(v: Any) -> str:
    try:
        return str(len(v))
    except TypeError:
        return "?"
