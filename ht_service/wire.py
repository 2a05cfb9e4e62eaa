"""The binary wire format: msgpack with numpy arrays as ``{"__nd__": [dtype, shape, bytes]}``.

No pickle anywhere: only plain msgpack types plus arrays of an allow-listed dtype, so decoding
an untrusted message can never run code. Sizes are checked before parsing and msgpack's own
container limits are set, so a small message cannot expand into a huge allocation.
See docs/protocol.md §1; the limits and the dtype list are the contract's (client.contract).
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import msgpack
import numpy as np

from client.contract import (
    JSON_MAX_DEPTH,
    JSON_MAX_NUMBER_CHARS,
    MAX_MESSAGE_BYTES,
    MAX_NDIM,
    WIRE_DTYPES,
)

__all__ = [
    "ALLOWED_DTYPES",
    "DEFAULT_MAX_BYTES",
    "JSON_MAX_DEPTH",
    "JSON_MAX_NUMBER_CHARS",
    "MAX_NDIM",
    "MessageTooLarge",
    "WireError",
    "loads_json",
    "pack",
    "unpack",
]

ND_KEY = "__nd__"
#: the allowed dtypes, the most dimensions and the default size limit: the contract's
ALLOWED_DTYPES = WIRE_DTYPES
DEFAULT_MAX_BYTES = MAX_MESSAGE_BYTES


class WireError(ValueError):
    """A message that is not valid on the wire (malformed, disallowed dtype, too large)."""


class MessageTooLarge(WireError):
    """The encoded message is larger than the allowed maximum."""


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return _encode_array(obj)
    if isinstance(obj, np.generic):
        if isinstance(obj, np.bool_):
            return bool(obj)
        if isinstance(obj, np.integer):
            return int(obj)
        if isinstance(obj, np.floating):
            return float(obj)
        raise WireError(f"cannot encode numpy scalar of dtype {obj.dtype}")
    if isinstance(obj, (bytearray, memoryview)):
        return bytes(obj)
    raise WireError(f"cannot encode object of type {type(obj).__name__} on the wire")


def _encode_array(arr: np.ndarray) -> dict[str, Any]:
    name = arr.dtype.name
    if name not in ALLOWED_DTYPES:
        raise WireError(f"array dtype {arr.dtype} is not allowed on the wire")
    if arr.ndim > MAX_NDIM:
        raise WireError(f"array has {arr.ndim} dimensions, at most {MAX_NDIM} allowed")
    little = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
    data = np.ascontiguousarray(little).tobytes()
    return {ND_KEY: [name, list(arr.shape), data]}


def pack(obj: Any) -> bytes:
    """Encode ``obj`` (maps, lists, str, bytes, numbers, numpy arrays) as msgpack bytes."""
    try:
        return msgpack.packb(obj, default=_encode_default, use_bin_type=True, strict_types=False)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"cannot encode message: {exc}") from exc


def _decode_array(value: Any) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3:
        raise WireError(f"{ND_KEY} must be [dtype, shape, data], got {type(value).__name__}")
    dtype_name, shape, data = value
    if not isinstance(dtype_name, str) or dtype_name not in ALLOWED_DTYPES:
        raise WireError(f"array dtype {dtype_name!r} is not allowed on the wire")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise WireError(f"array shape must be a list of at most {MAX_NDIM} ints, got {shape!r}")
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise WireError(f"array shape must hold non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"array data must be bytes, got {type(data).__name__}")
    dtype = np.dtype(dtype_name).newbyteorder("<")
    expected = math.prod(shape) * dtype.itemsize
    if expected != len(data):
        raise WireError(
            f"array data has {len(data)} bytes, shape {shape} of {dtype_name} needs {expected}"
        )
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    return arr.astype(arr.dtype.newbyteorder("="), copy=False)


def _object_hook(obj: dict[Any, Any]) -> Any:
    if ND_KEY in obj:
        if len(obj) != 1:
            raise WireError(f"a map with {ND_KEY!r} must have no other key")
        return _decode_array(obj[ND_KEY])
    return obj


def unpack(data: bytes | bytearray | memoryview, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Decode one msgpack message, refusing anything larger than ``max_bytes``.

    Arrays come back read-only (they are views of the message bytes); copy before writing.

    Raises :class:`MessageTooLarge` or :class:`WireError` (both ValueError) naming the problem.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"message must be bytes, got {type(data).__name__}")
    n = len(data)
    if n > max_bytes:
        raise MessageTooLarge(f"message is {n} bytes, the limit is {max_bytes}")
    if n == 0:
        raise WireError("empty message")
    try:
        return msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=True,
            object_hook=_object_hook,
            ext_hook=_refuse_ext,
            max_bin_len=max_bytes,
            max_str_len=min(max_bytes, 1 << 20),
            max_array_len=min(max_bytes, 1 << 20),
            max_map_len=min(max_bytes, 1 << 16),
            max_ext_len=min(max_bytes, 1 << 20),  # ext_hook refuses every extension
        )
    except WireError:
        raise
    except msgpack.ExtraData as exc:
        raise WireError("message has trailing bytes after one msgpack value") from exc
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as exc:
        detail = str(exc) or type(exc).__name__
        raise WireError(f"not valid msgpack: {detail}") from exc


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack extension types are not allowed (got type {code})")


# A JSON string literal (unrolled: no backtracking), removed before counting brackets.
_JSON_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_OPEN = np.zeros(256, np.int32)
_OPEN[[ord("["), ord("{")]] = 1
_OPEN[[ord("]"), ord("}")]] = -1


def json_depth(text: str) -> int:
    """The deepest bracket nesting of ``text`` outside string literals, found without parsing
    (a linear scan, so a body of 100 000 ``[`` costs a millisecond, not a RecursionError)."""
    stripped = _JSON_STRING.sub("", text).encode("utf-8", errors="replace")
    if not stripped:
        return 0
    steps = _OPEN[np.frombuffer(stripped, dtype=np.uint8)]
    return max(0, int(np.cumsum(steps).max()))


def loads_json(
    data: str | bytes | bytearray | memoryview,
    *,
    max_depth: int = JSON_MAX_DEPTH,
    max_number_chars: int = JSON_MAX_NUMBER_CHARS,
) -> Any:
    """Parse untrusted JSON with bounded cost: nesting at most ``max_depth`` (checked before
    parsing), number literals of at most ``max_number_chars`` characters (a 5000-digit integer
    is refused, not converted), and no ``NaN`` / ``Infinity`` (not JSON). Raises
    :class:`WireError` naming the problem."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise WireError(f"not UTF-8 (invalid byte at offset {exc.start})") from None
    elif isinstance(data, str):
        text = data
    else:
        raise WireError(f"JSON must be text, got {type(data).__name__}")
    depth = json_depth(text)
    if depth > max_depth:
        raise WireError(f"JSON nested {depth} levels deep; the limit is {max_depth}")

    def number(cast: Any) -> Any:
        def parse(literal: str) -> Any:
            if len(literal) > max_number_chars:
                raise WireError(
                    f"a JSON number of {len(literal)} characters; the limit is {max_number_chars}"
                )
            value = cast(literal)
            if isinstance(value, float) and not math.isfinite(value):
                raise WireError(f"the JSON number {literal} does not fit a float64")
            return value

        return parse

    def constant(name: str) -> Any:
        raise WireError(f"{name} is not valid JSON (numbers must be finite)")

    try:
        return json.loads(
            text, parse_int=number(int), parse_float=number(float), parse_constant=constant
        )
    except json.JSONDecodeError as exc:
        raise WireError(f"not valid JSON: {exc}") from None
    except RecursionError:  # not reached below max_depth; kept as a last line
        raise WireError("JSON nested too deeply") from None
