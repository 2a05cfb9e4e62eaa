"""The audio-visual behaviour-cloning policy (torch): config, model, loaders, dataset, training.

Heavy submodules load lazily: ``from ht_service.policy import ModelConfig`` does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "VARIANTS",
    "ByolConfig",
    "ModelConfig",
    "Normalization",
    "PolicyNet",
    "TrainConfig",
    "count_parameters",
    "load_run",
]

_LAZY = {
    "VARIANTS": "ht_service.policy.config",
    "ModelConfig": "ht_service.policy.config",
    "TrainConfig": "ht_service.policy.config",
    "ByolConfig": "ht_service.policy.config",
    "Normalization": "ht_service.policy.normalization",
    "PolicyNet": "ht_service.policy.model",
    "count_parameters": "ht_service.policy.model",
    "load_run": "ht_service.policy.run",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'ht_service.policy' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
