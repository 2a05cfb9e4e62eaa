"""Action and audio normalisation statistics (computed on the training split; no torch)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Normalization"]


@dataclass
class Normalization:
    """What the model was trained against; saved with it and copied into bundles.

    ``frontend`` is the full frontend config dict *with* the per-bin normalisation applied (the
    model's audio input is that frontend's output), so serving uses exactly it.
    """

    action_mean: np.ndarray  # (6,)
    action_std: np.ndarray  # (6,)
    audio_mean: np.ndarray | None = None  # (F,) per-bin, before normalisation
    audio_std: np.ndarray | None = None
    frontend: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.action_mean = np.asarray(self.action_mean, dtype=np.float64).reshape(-1)
        self.action_std = np.asarray(self.action_std, dtype=np.float64).reshape(-1)
        if self.action_mean.shape != self.action_std.shape:
            raise ValueError(
                f"action_mean and action_std must have the same shape, got "
                f"{self.action_mean.shape} and {self.action_std.shape}"
            )
        if np.any(self.action_std <= 0):
            raise ValueError(f"action_std must be positive, got {self.action_std}")
        if self.audio_mean is not None:
            self.audio_mean = np.asarray(self.audio_mean, dtype=np.float64).reshape(-1)
            self.audio_std = np.asarray(self.audio_std, dtype=np.float64).reshape(-1)

    def normalize_actions(self, a: np.ndarray) -> np.ndarray:
        return (np.asarray(a) - self.action_mean) / self.action_std

    def denormalize_actions(self, a: np.ndarray) -> np.ndarray:
        return np.asarray(a) * self.action_std + self.action_mean

    def to_dict(self) -> dict[str, Any]:
        return {
            "action_mean": self.action_mean.tolist(),
            "action_std": self.action_std.tolist(),
            "audio_mean": None if self.audio_mean is None else self.audio_mean.tolist(),
            "audio_std": None if self.audio_std is None else self.audio_std.tolist(),
            "frontend": self.frontend,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalization:
        if not isinstance(d, dict):
            raise TypeError(f"Normalization.from_dict expects a dict, got {type(d).__name__}")
        try:
            return cls(
                action_mean=np.asarray(d["action_mean"]),
                action_std=np.asarray(d["action_std"]),
                audio_mean=None if d.get("audio_mean") is None else np.asarray(d["audio_mean"]),
                audio_std=None if d.get("audio_std") is None else np.asarray(d["audio_std"]),
                frontend=d.get("frontend"),
                extra=dict(d.get("extra") or {}),
            )
        except KeyError as exc:
            raise ValueError(f"normalization dict is missing {exc.args[0]!r}") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> Normalization:
        return cls.from_dict(json.loads(Path(path).read_text()))
