"""Image augmentation with an explicit random generator (reproducible, resumable runs)."""

from __future__ import annotations

import torch
from torchvision.transforms.v2 import functional as TF

__all__ = ["color_jitter"]


def _uniform(gen: torch.Generator | None, lo: float, hi: float) -> float:
    return float(torch.empty(()).uniform_(lo, hi, generator=gen))


def color_jitter(
    images: torch.Tensor,
    strength: tuple[float, float, float, float],
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """torchvision-style ColorJitter(brightness, contrast, saturation, hue) with one draw of the
    factors and of their order, applied alike to every image of ``images`` (F, 3, H, W) uint8."""
    b, c, s, h = strength
    order = torch.randperm(4, generator=generator).tolist()
    factors = [
        _uniform(generator, max(0.0, 1 - b), 1 + b) if b > 0 else None,
        _uniform(generator, max(0.0, 1 - c), 1 + c) if c > 0 else None,
        _uniform(generator, max(0.0, 1 - s), 1 + s) if s > 0 else None,
        _uniform(generator, -h, h) if h > 0 else None,
    ]
    out = images
    for i in order:
        f = factors[i]
        if f is None:
            continue
        if i == 0:
            out = TF.adjust_brightness(out, f)
        elif i == 1:
            out = TF.adjust_contrast(out, f)
        elif i == 2:
            out = TF.adjust_saturation(out, f)
        else:
            out = TF.adjust_hue(out, f)
    return out
