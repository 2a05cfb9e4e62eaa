"""BYOL-A in-domain pre-training of the audio encoder (the paper's BYOL-A baseline).

Data: one log-mel window (frontend preset ``byola16k``, un-normalised, ``ln`` compression) per
control step of every episode. Augmentations follow BYOL-A v1, each view independently:

1. running normalisation: a scalar mean/std accumulated over the first ``running_norm_epochs``
   epochs' samples, then frozen;
2. mixup against a FIFO memory of past samples (``mixup_memory`` items) in the linear domain:
   ``log((1 - l) exp(x) + l exp(m))`` with ``l = mixup_ratio * U(0, 1)``;
3. random resize crop: the spectrogram centred on a zero canvas ``virtual_crop_scale`` times its
   size (freq x time), a crop of ``freq_scale`` x ``time_scale`` of the original size, resized
   back with bicubic interpolation (align_corners=True);

then each batch of views is standardised over (batch, freq, time). BYOL: an online encoder +
projector + predictor chases an EMA target (encoder + projector); symmetric loss
``2 - 2 cos``. The encoder's state dict (``features.*``, ``fc.*``) is saved in ``byola.pt``;
``ht train --variant byola --byola RUN/byola.pt`` starts from it.
"""

from __future__ import annotations

import copy
import json
import math
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ht_service.policy.config import ByolConfig
from ht_service.policy.encoders import ByolaNTT2020

__all__ = ["BYOLA_FORMAT", "ByolaAugment", "byol_loss", "pretrain_byola"]

BYOLA_FORMAT = "hearing-touch-byola"


def _mlp(din: int, hidden: int, dout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(din, hidden),
        nn.BatchNorm1d(hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, dout),
    )


class ByolaAugment:
    """BYOL-A v1 augmentation chain on (1, F, T) log-mel tensors (BYOL-A's layout)."""

    def __init__(self, cfg: ByolConfig, n_samples_per_epoch: int, generator: torch.Generator):
        self.cfg = cfg
        self.gen = generator
        self.memory: list[torch.Tensor] = []
        self.norm_limit = cfg.running_norm_epochs * n_samples_per_epoch
        self.n_seen = 0
        self.sum = 0.0
        self.sum_sq = 0.0
        self.count = 0

    def _u(self, lo: float = 0.0, hi: float = 1.0) -> float:
        return float(torch.empty(()).uniform_(lo, hi, generator=self.gen))

    def running_norm(self, x: torch.Tensor) -> torch.Tensor:
        if self.n_seen < self.norm_limit:
            self.sum += float(x.sum())
            self.sum_sq += float((x * x).sum())
            self.count += x.numel()
            self.n_seen += 1
        mean = self.sum / max(self.count, 1)
        std = math.sqrt(max(self.sum_sq / max(self.count, 1) - mean * mean, 1e-12))
        return (x - mean) / std

    def mixup(self, x: torch.Tensor) -> torch.Tensor:
        out = x
        if self.memory:
            lam = self.cfg.mixup_ratio * self._u()
            j = int(torch.randint(0, len(self.memory), (), generator=self.gen))
            z = (1.0 - lam) * x.exp() + lam * self.memory[j].exp()
            out = torch.log(z + self.cfg.log_eps)
        self.memory.append(x)
        if len(self.memory) > self.cfg.mixup_memory:
            self.memory.pop(0)
        return out

    def random_resize_crop(self, x: torch.Tensor) -> torch.Tensor:
        _, f, t = x.shape
        vf = int(f * self.cfg.virtual_crop_scale[0])
        vt = int(t * self.cfg.virtual_crop_scale[1])
        canvas = torch.zeros((1, vf, vt), dtype=x.dtype)
        f0, t0 = (vf - f) // 2, (vt - t) // 2
        canvas[:, f0 : f0 + f, t0 : t0 + t] = x
        cf = min(vf, max(1, int(f * self._u(*self.cfg.freq_scale))))
        ct = min(vt, max(1, int(t * self._u(*self.cfg.time_scale))))
        i = int(torch.randint(0, vf - cf + 1, (), generator=self.gen))
        j = int(torch.randint(0, vt - ct + 1, (), generator=self.gen))
        crop = canvas[:, i : i + cf, j : j + ct]
        out = F.interpolate(crop[None], size=(f, t), mode="bicubic", align_corners=True)
        return out[0]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.random_resize_crop(self.mixup(self.running_norm(x)))


def _normalize_batch(x: torch.Tensor) -> torch.Tensor:
    mean = x.mean(dim=(0, 2, 3), keepdim=True)
    std = x.std(dim=(0, 2, 3), keepdim=True)
    return (x - mean) / (std + 1e-8)


def byol_loss(p: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    return (2 - 2 * F.cosine_similarity(p, z.detach(), dim=-1)).mean()


def _windows(episodes: Any, cfg: ByolConfig, frontend: ModuleType | None) -> np.ndarray:
    """(N, 1, F, T) un-normalised log-mel windows, one per control step."""
    from ht_service.episodes import EpisodeReader
    from ht_service.policy.dataset import (
        audio_window_ends,
        frame_indices_for_steps,
        load_folder,
        load_frontend,
    )

    fe = frontend or load_frontend()
    fcfg = fe.FrontendConfig.preset(cfg.frontend_preset)
    if fcfg.n_bins != cfg.n_mels:
        raise ValueError(
            f"preset {cfg.frontend_preset!r} has {fcfg.n_bins} bins but n_mels is {cfg.n_mels}"
        )
    paths, _bad = load_folder(episodes)
    if not paths:
        raise ValueError(f"no usable episodes in {episodes!s}")
    out = []
    for p in paths:
        with EpisodeReader(p) as r:
            md = r.meta["metadata"]
            fc = fcfg
            if "adc_bias" in md or "adc_scale" in md:
                import dataclasses

                fc = dataclasses.replace(
                    fcfg,
                    adc_bias=float(md.get("adc_bias", fcfg.adc_bias)),
                    adc_scale=float(md.get("adc_scale", fcfg.adc_scale)),
                )
            cur, _ = frame_indices_for_steps(r.frame_times_s, r.step_times_s, [0], 30.0)
            ends = audio_window_ends(r, cur)[:: max(1, int(cfg.window_stride))]
            audio = r.audio_for_frontend(fc)  # gaps as the streaming frontend fills them
            spec = fe.spectrogram_batch(audio, r.meta["audio_rate_hz"], fc, ends)
            out.append(np.asarray(spec, dtype=np.float32).transpose(0, 1, 3, 2))
    return np.concatenate(out, axis=0)


def pretrain_byola(
    episodes: Any,
    out: str | Path,
    cfg: ByolConfig | None = None,
    *,
    progress: bool = True,
    device: str | None = None,
    frontend: ModuleType | None = None,
) -> dict[str, Any]:
    """Pre-train AudioNTT2020 with BYOL-A on a task's audio; writes ``out/byola.pt``."""
    cfg = cfg or ByolConfig.paper()
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = torch.from_numpy(_windows(episodes, cfg, frontend))
    n = data.shape[0]
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    encoder = ByolaNTT2020(n_mels=cfg.n_mels, d=cfg.feature_d, channels=cfg.channels)
    projector = _mlp(cfg.feature_d, cfg.proj_dim, cfg.proj_size)
    predictor = _mlp(cfg.proj_size, cfg.proj_dim, cfg.proj_size)
    online = nn.Sequential(encoder, projector).to(dev)
    predictor.to(dev)
    target = copy.deepcopy(online)
    for p in target.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(list(online.parameters()) + list(predictor.parameters()), lr=cfg.lr)
    augment = ByolaAugment(cfg, n, gen)
    batch = min(cfg.batch_size, n)
    if batch < 2:
        raise ValueError(f"BYOL-A needs at least 2 windows, got {n}")
    from tqdm import tqdm

    metrics = []
    t_start = time.time()
    (out / "metrics.jsonl").write_text("")
    for epoch in range(1, cfg.epochs + 1):
        online.train()
        predictor.train()
        order = torch.randperm(n, generator=gen)
        steps = n // batch  # drop the ragged end: BatchNorm needs > 1 sample
        total = 0.0
        bar = tqdm(range(steps), desc=f"byol-a {epoch}/{cfg.epochs}", disable=not progress,
                   leave=False, file=sys.stderr)  # fmt: skip
        for s in bar:
            idx = order[s * batch : (s + 1) * batch]
            xs = data[idx]
            v1 = _normalize_batch(torch.stack([augment(x) for x in xs])).to(dev)
            v2 = _normalize_batch(torch.stack([augment(x) for x in xs])).to(dev)
            z1, z2 = online(v1), online(v2)
            with torch.no_grad():
                t1, t2 = target(v1), target(v2)
            loss = byol_loss(predictor(z1), t2) + byol_loss(predictor(z2), t1)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            with torch.no_grad():
                for pt, po in zip(target.parameters(), online.parameters(), strict=True):
                    pt.mul_(cfg.ema_decay).add_(po.detach(), alpha=1 - cfg.ema_decay)
                for bt, bo in zip(target.buffers(), online.buffers(), strict=True):
                    bt.copy_(bo)
            total += float(loss.detach())
            bar.set_postfix(loss=f"{total / (s + 1):.4f}")
        bar.close()
        row = {
            "epoch": epoch,
            "loss": total / max(steps, 1),
            "time_s": round(time.time() - t_start, 3),
        }
        metrics.append(row)
        with open(out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
    state = {k: v.detach().cpu() for k, v in encoder.state_dict().items()}
    mean = augment.sum / max(augment.count, 1)
    std = math.sqrt(max(augment.sum_sq / max(augment.count, 1) - mean * mean, 1e-12))
    tmp = out / "byola.pt.tmp"
    torch.save(
        {
            "format": BYOLA_FORMAT,
            "version": 1,
            "state_dict": state,
            "config": cfg.to_dict(),
            "running_norm": [mean, std],
            "n_windows": n,
        },
        tmp,
    )
    tmp.replace(out / "byola.pt")
    _plot(metrics, out / "loss.png")
    record = {"windows": n, "epochs": cfg.epochs, "final_loss": metrics[-1]["loss"],
              "wall_s": round(time.time() - t_start, 3), "out": str(out / "byola.pt")}  # fmt: skip
    (out / "training.json").write_text(json.dumps(record, indent=2))
    return record


def _plot(metrics: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([m["epoch"] for m in metrics], [m["loss"] for m in metrics])
    ax.set_xlabel("epoch")
    ax.set_ylabel("BYOL loss")
    ax.set_title("BYOL-A pre-training")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
