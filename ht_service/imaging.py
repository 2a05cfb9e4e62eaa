"""Image decoding and preprocessing shared by training and serving (numpy + Pillow, no torch).

Serving-time preprocessing that differs from training-time preprocessing is one of the most
common silent failures of policy servers, so there is exactly one implementation here and the
:class:`ImageSpec` travels inside the model bundle.

Pipeline: decode JPEG -> RGB uint8 (H, W, 3) -> resize so the short side is ``resize_short``
(Pillow bilinear with its built-in antialiasing, rounded output size) -> crop ``crop`` x ``crop``
(centre for evaluation; training may pick a random offset) -> float32 (3, crop, crop) in 0..255.
The 0..255 range is the R3M input convention: the vision encoder divides by 255 and applies the
ImageNet mean/std itself.
"""

from __future__ import annotations

import io
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from PIL import Image

__all__ = [
    "ImageSpec",
    "crop",
    "decode_jpeg",
    "encode_jpeg",
    "preprocess",
    "resize_short",
]


@dataclass(frozen=True)
class ImageSpec:
    """How camera frames become encoder inputs. Defaults are R3M's (resize 256, crop 224)."""

    resize_short: int = 256
    crop: int = 224

    def __post_init__(self) -> None:
        for name in ("resize_short", "crop"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"ImageSpec.{name} must be a positive int, got {value!r}")
        if self.crop > self.resize_short:
            raise ValueError(
                f"ImageSpec.crop ({self.crop}) must not exceed resize_short ({self.resize_short})"
            )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "value_range": "0..255", "layout": "CHW", "channels": "RGB"}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ImageSpec:
        if not isinstance(d, dict):
            raise TypeError(f"ImageSpec.from_dict expects a dict, got {type(d).__name__}")
        if d.get("value_range", "0..255") != "0..255":
            raise ValueError(f"unsupported image value_range {d.get('value_range')!r}")
        try:
            return cls(resize_short=int(d["resize_short"]), crop=int(d["crop"]))
        except KeyError as exc:
            raise ValueError(f"ImageSpec dict is missing {exc.args[0]!r}: {d!r}") from None


def _check_rgb(name: str, rgb: np.ndarray) -> np.ndarray:
    arr = np.asarray(rgb)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"{name} must be uint8 (H, W, 3), got {arr.dtype} {arr.shape}")
    return arr


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG (or any Pillow-readable image) bytes -> RGB uint8 (H, W, 3)."""
    if not isinstance(data, (bytes, bytearray, memoryview, np.ndarray)):
        raise TypeError(f"data must be bytes, got {type(data).__name__}")
    raw = bytes(data) if not isinstance(data, np.ndarray) else data.tobytes()
    if not raw:
        raise ValueError("data is empty: not an image")
    try:
        with Image.open(io.BytesIO(raw)) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except (OSError, SyntaxError) as exc:
        raise ValueError(f"data is not a decodable image ({len(raw)} bytes): {exc}") from None


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """RGB uint8 (H, W, 3) -> JPEG bytes."""
    arr = _check_rgb("rgb", rgb)
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"quality must be in 1..100, got {quality!r}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr), "RGB").save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def resize_short(rgb: np.ndarray, size: int) -> np.ndarray:
    """Resize so the short side is ``size`` pixels, keeping the aspect ratio (uint8 out)."""
    arr = _check_rgb("rgb", rgb)
    h, w = arr.shape[:2]
    if min(h, w) == size:
        return arr
    if h <= w:
        new_h, new_w = size, max(size, round(w * size / h))
    else:
        new_h, new_w = max(size, round(h * size / w)), size
    im = Image.fromarray(np.ascontiguousarray(arr), "RGB").resize(
        (new_w, new_h), Image.Resampling.BILINEAR
    )
    return np.asarray(im, dtype=np.uint8)


def crop(rgb: np.ndarray, size: int, top: int | None = None, left: int | None = None) -> np.ndarray:
    """Crop ``size`` x ``size`` at (top, left); centred where an offset is None. uint8 out."""
    arr = _check_rgb("rgb", rgb)
    h, w = arr.shape[:2]
    if size > h or size > w:
        raise ValueError(f"crop size {size} exceeds image size {h}x{w}")
    top = (h - size) // 2 if top is None else int(top)
    left = (w - size) // 2 if left is None else int(left)
    if not (0 <= top <= h - size and 0 <= left <= w - size):
        raise ValueError(f"crop offset ({top}, {left}) out of range for {h}x{w} and size {size}")
    return arr[top : top + size, left : left + size]


def preprocess(rgb_uint8: np.ndarray, spec: ImageSpec) -> np.ndarray:
    """Evaluation preprocessing: RGB uint8 (H, W, 3) -> float32 (3, crop, crop) in 0..255."""
    if not isinstance(spec, ImageSpec):
        raise TypeError(f"spec must be an ImageSpec, got {type(spec).__name__}")
    out = crop(resize_short(rgb_uint8, spec.resize_short), spec.crop)
    return np.ascontiguousarray(out.transpose(2, 0, 1), dtype=np.float32)
