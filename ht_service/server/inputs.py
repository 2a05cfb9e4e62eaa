"""Validation of client inputs (audio blocks, frames, ids), shared by HTTP and WebSocket.

Every check raises :class:`InputError` with the field name and what was wrong, so the HTTP side
answers a 4xx JSON error and the WebSocket side a close code with a reason.
"""

from __future__ import annotations

import warnings
from typing import Any, TypeVar

import numpy as np
from PIL import Image
from pydantic import BaseModel, ValidationError

from client.contract import AUDIO_DTYPES, MAX_CHANNELS, problem, shown
from ht_service.imaging import ImageLimits, ImageRefused, decode_limited, inspect_image

# Pillow warns (once per call site) when a header declares more than Image.MAX_IMAGE_PIXELS; the
# server checks its own, smaller limits from the header and refuses such images with a 413 /
# 4400, so the warning would only add noise to the log.
warnings.filterwarnings("ignore", category=Image.DecompressionBombWarning)

__all__ = [
    "AUDIO_DTYPES",
    "InputError",
    "audio_from_pcm",
    "check_audio_array",
    "check_channel_mask",
    "check_image",
    "decode_image",
    "frames_list",
    "image_limits",
    "shown",
    "validated",
]

M = TypeVar("M", bound=BaseModel)


class InputError(ValueError):
    """Bad client input. ``status`` is the HTTP status, ``code`` the error code."""

    def __init__(self, field: str, message: str, status: int = 400, code: str = "bad_field"):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.status = status
        self.code = code


def validated(model: type[M], data: Any, context: dict[str, Any] | None = None) -> M:
    """``data`` as the contract's ``model``; the first problem as :class:`InputError` naming
    the field (422 ``invalid_value`` for a value out of range, else 400 ``bad_field``)."""
    try:
        return model.model_validate(data, context=context)
    except ValidationError as exc:
        p = problem(exc, model)
        raise InputError(
            p.field,
            p.message,
            422 if p.invalid else 400,
            "invalid_value" if p.invalid else "bad_field",
        ) from None


def check_channel_mask(v: Any, channels: int, key: str = "channel_mask") -> list[bool] | None:
    if v is None:
        return None
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, bool) for x in v):
        raise InputError(key, "must be a list of booleans")
    if len(v) != channels:
        raise InputError(key, f"has {len(v)} entries for {channels} channels", 422, "invalid_value")
    if not any(v):
        raise InputError(key, "masks every channel", 422, "invalid_value")
    return list(v)


def audio_from_pcm(pcm: Any, channels: int, dtype: str, key: str = "pcm") -> np.ndarray:
    """Interleaved little-endian PCM bytes -> (n, channels) array of ``dtype``."""
    if not isinstance(pcm, (bytes, bytearray, memoryview)):
        raise InputError(key, f"must be bytes, got {type(pcm).__name__}")
    dt = np.dtype(dtype).newbyteorder("<")
    frame = channels * dt.itemsize
    if len(pcm) % frame != 0:
        raise InputError(
            key, f"has {len(pcm)} bytes, not a multiple of {channels} channels x {dt.itemsize} B"
        )
    arr = np.frombuffer(bytes(pcm), dtype=dt).reshape(-1, channels)
    return arr.astype(arr.dtype.newbyteorder("="), copy=False)


def check_audio_array(
    arr: Any, channels: int | None, dtype: str | None, key: str = "audio"
) -> np.ndarray:
    """An nd audio field: (n, C) (or (n,) mono) of an allowed capture dtype."""
    if not isinstance(arr, np.ndarray):
        raise InputError(key, f"must be an array ({{'__nd__': ...}}), got {type(arr).__name__}")
    if arr.dtype.name not in AUDIO_DTYPES:
        raise InputError(key, f"dtype {arr.dtype.name} is not one of {list(AUDIO_DTYPES)}")
    if dtype is not None and arr.dtype.name != dtype:
        raise InputError(key, f"dtype {arr.dtype.name} differs from the declared {dtype}")
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise InputError(key, f"expected 2-D (samples, channels), got shape {arr.shape}")
    if channels is not None and arr.shape[1] != channels:
        raise InputError(key, f"has {arr.shape[1]} channels, the session declared {channels}")
    if not 1 <= arr.shape[1] <= MAX_CHANNELS:
        raise InputError(key, f"has {arr.shape[1]} channels, allowed 1..{MAX_CHANNELS}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise InputError(key, "holds NaN or infinite samples")
    return arr


def image_limits(limits: int | ImageLimits) -> ImageLimits:
    """``limits`` as :class:`ImageLimits` (a bare int is a pixel limit with the default side and
    aspect limits)."""
    if isinstance(limits, ImageLimits):
        return limits
    return ImageLimits(max_pixels=int(limits))


def _refused(key: str, exc: ImageRefused) -> InputError:
    if exc.too_large:
        return InputError(key, str(exc), 413, "too_large")
    return InputError(key, str(exc), 400, "bad_frame")


def decode_image(v: Any, limits: int | ImageLimits, key: str = "frame") -> np.ndarray:
    """A frame field: image bytes (RGB JPEG/PNG) or nd uint8 (H, W, 3) -> RGB uint8 (H, W, 3).

    Size, aspect, format and mode are checked from the image header before decoding
    (``ht_service.imaging.decode_limited``): no decompression bombs, no gigabyte resizes.
    """
    lim = image_limits(limits)
    if isinstance(v, np.ndarray):
        if v.dtype != np.uint8 or v.ndim != 3 or v.shape[2] != 3:
            raise InputError(key, f"raw frames must be uint8 (H, W, 3), got {v.dtype} {v.shape}")
        why = lim.problem(int(v.shape[1]), int(v.shape[0]))
        if why is not None:
            raise _refused(key, ImageRefused(why, too_large=v.size > 0))
        return v
    if not isinstance(v, (bytes, bytearray, memoryview)):
        raise InputError(key, f"must be image bytes or a uint8 array, got {type(v).__name__}")
    try:
        return decode_limited(v, lim)
    except ImageRefused as exc:
        raise _refused(key, exc) from None


def check_image(v: Any, limits: int | ImageLimits, key: str = "frame") -> Any:
    """Cheap checks for the event loop: a raw frame's shape, or an image file's format, mode and
    size from its header. The full decode (:func:`decode_image`) happens later, in a worker."""
    if isinstance(v, np.ndarray):
        return decode_image(v, limits, key)  # arrays need no decoding
    if not isinstance(v, (bytes, bytearray, memoryview)):
        raise InputError(key, f"must be image bytes or a uint8 array, got {type(v).__name__}")
    data = bytes(v)
    try:
        inspect_image(data, image_limits(limits))
    except ImageRefused as exc:
        raise _refused(key, exc) from None
    return data


def frames_list(v: Any, n: int, max_pixels: int | ImageLimits, key: str = "frames") -> list[Any]:
    if not isinstance(v, (list, tuple)):
        raise InputError(key, f"must be a list of {n} frames, got {type(v).__name__}")
    if len(v) != n:
        raise InputError(
            key, f"must hold {n} frames (oldest first), got {len(v)}", 422, "invalid_value"
        )
    return [check_image(f, max_pixels, f"{key}[{i}]") for i, f in enumerate(v)]
