"""Run folders: what `ht train --out RUN` writes, and how to load the result.

RUN/
  model.pt            best-validation weights + config + normalisation (weights_only loadable)
  last.pt             everything needed to resume (optimizer, scheduler, RNG, epoch)
  config.json         model config, training config, variant, data split
  normalization.json  action mean/std (6,), audio per-bin mean/std (F,), normalised frontend
  metrics.jsonl       one JSON object per epoch
  training.json       the training record (episodes, pretrained sources, best epoch, timing)
  loss.png            training and validation curves
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ht_service.policy.config import ModelConfig
from ht_service.policy.model import PolicyNet
from ht_service.policy.normalization import Normalization

__all__ = ["MODEL_FORMAT", "atomic_torch_save", "load_model_file", "load_run"]

MODEL_FORMAT = "hearing-touch-policy"


def atomic_torch_save(obj: Any, path: Path) -> None:
    """torch.save to a temporary name then rename: a crash never leaves a half-written file."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_resume_state(out: Path) -> dict[str, Any]:
    """The ``out/last.pt`` a ``--resume`` continues from (what a training loop saved at the end
    of its last finished epoch)."""
    last_path = out / "last.pt"
    if not last_path.exists():
        raise FileNotFoundError(f"--resume: {last_path} does not exist")
    return torch.load(last_path, map_location="cpu", weights_only=True)


def load_model_file(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"model file {str(path)!r} does not exist")
    obj = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict) or obj.get("format") != MODEL_FORMAT:
        raise ValueError(f"{p} is not a hearing-touch policy file (format {MODEL_FORMAT!r})")
    return obj


def load_run(run: str | Path) -> tuple[PolicyNet, ModelConfig, Normalization]:
    """The best-validation network (eval mode, CPU), its config and normalisation."""
    p = Path(run)
    model_file = p / "model.pt" if p.is_dir() else p
    obj = load_model_file(model_file)
    cfg = ModelConfig.from_dict(obj["config"])
    net = PolicyNet(cfg)
    net.load_state_dict(obj["state_dict"])
    net.eval()
    norm = Normalization.from_dict(obj["normalization"])
    return net, cfg, norm
