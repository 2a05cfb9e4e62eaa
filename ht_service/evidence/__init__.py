"""The evidence pipeline: the paper's comparison reproduced in simulation through the
real service, from one command.

    ht evidence run --preset smoke|compact|paper --out DIR
    ht evidence report DIR

Stages (each resumable; see docs/evidence.md): simulated demonstrations -> BYOL-A in-domain
pre-training -> behaviour cloning of every variant and seed -> ONNX export -> a real uvicorn
server per bundle on 127.0.0.1 -> closed-loop rollouts through the client's streaming client,
executor and safety layer -> t-SNE -> report (docs/results.md with PNG plots, raw per-rollout
JSONL/CSV beside it).

Light on import: the heavy parts (torch, MuJoCo, the client) load inside the stages.
"""

from __future__ import annotations

__all__ = ["PRESETS", "Preset", "wilson_interval"]

from ht_service.evidence.presets import PRESETS, Preset
from ht_service.evidence.stats import wilson_interval
