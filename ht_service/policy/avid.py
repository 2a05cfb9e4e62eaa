"""In-domain AVID: audio-visual instance discrimination with cross-modal agreement.

The objective of Morgado, Vasconcelos and Misra, "Audio-Visual Instance Discrimination with
Cross-Modal Agreement" (CVPR 2021; reference code github.com/facebookresearch/AVID-CMA), on
unlabelled clips cut from any folder of episode files (demonstrations or ``ht sim play``):

* a clip is the 2 s audio window of one control step (the policy's window: it ends at that
  step's frame capture time + the episode's ``mic_latency_s``, computed by the shared frontend
  from ``EpisodeReader.audio_for_frontend``) and the frames at ``clip_offsets`` before it;
* the audio network is the policy's AVID ``Conv2D`` (:class:`AVIDAudioEncoder`), the visual
  network a small R(2+1)D over the frame clip (:class:`VideoEncoder`); each has a projection head
  (Linear-ReLU-...-Linear, AVID's ``Head``) into a shared, L2-normalised embedding;
* two memory banks (one slot per training clip; video and audio) start as random unit vectors
  and follow each clip's embeddings with momentum ``m`` (slot <- normalise(m * slot +
  (1 - m) * embedding));
* Cross-AVID: each clip's video embedding must pick its own clip's *audio* memory out of
  ``num_negatives`` other clips' audio memories, and its audio embedding its own *video*
  memory, at temperature ``temperature``; the loss is AVID's NCE (a positive's probability of
  coming from the data vs. noise, with the partition function fixed from the first batch's mean
  exponentiated negative score) or, as an option, InfoNCE;
* CMA (``cma``): every ``cma_resample_every`` epochs, each clip's ``cma_pos_k`` neighbours by
  agreement of the two memory banks (``consensus``: the lower of the video and audio cosine
  similarities) become a positive set; the loss adds within-modal discrimination of that set
  (video against video memories, audio against audio) with ``cma_num_negatives_within``
  negatives drawn outside it, weighted equally with the cross-modal instance term (AVID-CMA's
  InstX + PosW).

Output (``ht pretrain avid --out RUN``): ``RUN/encoders.safetensors`` holds the audio encoder
under ``audio_avid.`` with its provenance (``ht train --encoders``; docs/training.md),
``RUN/avid.pt`` all networks, ``RUN/last.pt`` what ``--resume`` needs, ``metrics.jsonl`` and
``loss.png`` the curves, ``training.json`` the record with the held-out audio -> video retrieval
accuracy (top-1 / top-5 among N held-out clips, and chance) before and after training.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ht_service.policy.config import AvidConfig
from ht_service.policy.encoders import IMAGENET_MEAN, IMAGENET_STD, AVIDAudioEncoder
from ht_service.policy.run import atomic_torch_save, load_resume_state

__all__ = [
    "AVID_FORMAT",
    "AvidModel",
    "MemoryBank",
    "VideoEncoder",
    "nce_loss",
    "pretrain_avid",
    "retrieval_accuracy",
]

log = logging.getLogger(__name__)

AVID_FORMAT = "hearing-touch-avid"


# --------------------------------------------------------------------------------------------
# networks
# --------------------------------------------------------------------------------------------
class _R21Block(nn.Module):
    """A residual (2+1)D block: 1xkxk spatial conv, kx1x1 temporal conv, twice."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()

        def conv21(a: int, b: int, s: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv3d(a, b, (1, 3, 3), (1, s, s), (0, 1, 1), bias=False),
                nn.BatchNorm3d(b),
                nn.ReLU(inplace=True),
                nn.Conv3d(b, b, (3, 1, 1), 1, (1, 0, 0), bias=False),
            )

        self.conv1 = conv21(cin, cout, stride)
        self.bn1 = nn.BatchNorm3d(cout)
        self.conv2 = conv21(cout, cout, 1)
        self.bn2 = nn.BatchNorm3d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.down: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(
                nn.Conv3d(cin, cout, 1, (1, stride, stride), bias=False), nn.BatchNorm3d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.down is None else self.down(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + idt)


class VideoEncoder(nn.Module):
    """Small R(2+1)D: (N, T, 3, S, S) RGB 0..255 -> (N, 8 * width).

    A (2+1)D stem (1x7x7/2 spatial, 3x1x1 temporal), four residual (2+1)D blocks of widths
    w, 2w, 4w, 8w (spatial strides 1, 2, 2, 2; time kept), global average pool. It normalises
    with the ImageNet mean/std inside, as the policy's vision encoder does.
    """

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        w = width
        self.stem = nn.Sequential(
            nn.Conv3d(3, w, (1, 7, 7), (1, 2, 2), (0, 3, 3), bias=False),
            nn.BatchNorm3d(w),
            nn.ReLU(inplace=True),
            nn.Conv3d(w, w, (3, 1, 1), 1, (1, 0, 0), bias=False),
            nn.BatchNorm3d(w),
            nn.ReLU(inplace=True),
        )
        self.layers = nn.Sequential(
            _R21Block(w, w, 1), _R21Block(w, 2 * w, 2), _R21Block(2 * w, 4 * w, 2),
            _R21Block(4 * w, 8 * w, 2),
        )  # fmt: skip
        self.pool = nn.AdaptiveAvgPool3d(1)
        self.out_dim = 8 * w
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1, 1) * 255.0
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1, 1) * 255.0
        self.register_buffer("mean", mean, False)
        self.register_buffer("std", std, False)

    def forward(self, clips: torch.Tensor) -> torch.Tensor:
        if clips.ndim != 5 or clips.shape[2] != 3:
            raise ValueError(f"clips must be (N, T, 3, S, S), got {tuple(clips.shape)}")
        x = (clips.transpose(1, 2) - self.mean) / self.std  # (N, 3, T, S, S)
        return torch.flatten(self.pool(self.layers(self.stem(x))), 1)


def _head(din: int, dims: tuple[int, ...]) -> nn.Sequential:
    """AVID's projection head: Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, d in enumerate(dims):
        layers.append(nn.Linear(din, int(d)))
        din = int(d)
        if i < len(dims) - 1:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class AvidModel(nn.Module):
    """Audio and video networks with their projection heads (AVID-CMA's ``AV_Wrapper``)."""

    def __init__(self, cfg: AvidConfig) -> None:
        super().__init__()
        self.audio_model = AVIDAudioEncoder(cfg.audio_width)
        self.video_model = VideoEncoder(cfg.video_width)
        self.audio_proj = _head(self.audio_model.out_dim, tuple(cfg.proj_dims))
        self.video_proj = _head(self.video_model.out_dim, tuple(cfg.proj_dims))

    def forward(self, clips: torch.Tensor, spec: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """L2-normalised (video, audio) embeddings."""
        v = F.normalize(self.video_proj(self.video_model(clips)), dim=1)
        a = F.normalize(self.audio_proj(self.audio_model(spec)), dim=1)
        return v, a


# --------------------------------------------------------------------------------------------
# the objective
# --------------------------------------------------------------------------------------------
class MemoryBank:
    """Video and audio memories, one unit vector per training clip, EMA-updated."""

    def __init__(self, n: int, dim: int, momentum: float, generator: torch.Generator) -> None:
        self.video = F.normalize(torch.randn(n, dim, generator=generator), dim=1)
        self.audio = F.normalize(torch.randn(n, dim, generator=generator), dim=1)
        self.momentum = float(momentum)

    @property
    def n(self) -> int:
        return int(self.video.shape[0])

    def update(self, idx: torch.Tensor, v: torch.Tensor, a: torch.Tensor) -> None:
        m = self.momentum
        with torch.no_grad():
            for bank, emb in ((self.video, v), (self.audio, a)):
                new = bank[idx] * m + emb.detach().cpu() * (1.0 - m)
                bank[idx] = F.normalize(new, dim=1)

    def state(self) -> dict[str, torch.Tensor]:
        return {"video": self.video.clone(), "audio": self.audio.clone()}

    def load(self, state: dict[str, torch.Tensor]) -> None:
        self.video = state["video"].clone()
        self.audio = state["audio"].clone()


def sample_excluding(excluded: torch.Tensor, n: int, k: int, gen: torch.Generator) -> torch.Tensor:
    """(B, k) indices drawn uniformly (with replacement) from 0..n-1 minus each row's sorted
    ``excluded`` (B, m) set: draw from n - m values and step past the excluded ones."""
    b, m = excluded.shape
    if n - m < 1:
        raise ValueError(f"no negatives left: {n} clips, {m} excluded per clip")
    r = torch.randint(0, n - m, (b, k), generator=gen)
    ref = excluded - torch.arange(m).unsqueeze(0)  # the j-th excluded value, minus j before it
    return r + (r.unsqueeze(2) >= ref.unsqueeze(1)).sum(2)


def same_episode_negatives(
    y: torch.Tensor, clips: ClipSet, k: int, gap_s: float, gen: torch.Generator
) -> torch.Tensor:
    """(B, k) clips of each anchor's own episode at least ``gap_s`` from it in time (uniform
    over those; clips are in time order within an episode). An anchor whose episode has none
    that far gets uniform draws over all other clips instead."""
    n = len(clips)
    t = clips.times_s
    out = torch.empty((len(y), k), dtype=torch.long)
    for i, yi in enumerate(y.tolist()):
        lo, hi = int(clips.episode_start[yi]), int(clips.episode_end[yi])
        a = lo + int(np.searchsorted(t[lo:hi], t[yi] - gap_s, side="right"))
        b = lo + int(np.searchsorted(t[lo:hi], t[yi] + gap_s, side="left"))
        before, after = a - lo, hi - b
        if before + after == 0:
            out[i] = sample_excluding(torch.tensor([[yi]]), n, k, gen)[0]
            continue
        r = torch.randint(0, before + after, (k,), generator=gen)
        out[i] = torch.where(r < before, lo + r, b + r - before)
    return out


def in_batch_loss(v: torch.Tensor, a: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric cross-modal InfoNCE among the batch's current embeddings (row i of ``v``
    matches row i of ``a``): the optional in-batch term (``in_batch_weight``)."""
    logits = v @ a.T / temperature
    target = torch.arange(v.shape[0], device=v.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def nce_loss(pos: torch.Tensor, neg: torch.Tensor, log_z: float, k: int) -> torch.Tensor:
    """AVID's NCE: ``pos`` (B, P) and ``neg`` (B, K) scores already divided by the temperature.

    With ``Z`` the fixed partition function (``exp(log_z)``), a score s has model probability
    ``exp(s) / Z``; the noise distribution is uniform over the memory (1/n, absorbed in Z).
    Loss = -mean_p log(e^p / (e^p + K Z)) - sum_neg log(K Z / (e^s + K Z)), averaged over B.
    Computed in the log domain (scores at T = 0.07 overflow exp in float32 otherwise).
    """
    lkz = math.log(k) + log_z
    lpos = -(pos - torch.logaddexp(pos, torch.full_like(pos, lkz))).mean(-1)
    lneg = -(lkz - torch.logaddexp(neg, torch.full_like(neg, lkz))).sum(-1)
    return (lpos + lneg).mean()


def info_nce_loss(pos: torch.Tensor, neg: torch.Tensor) -> torch.Tensor:
    """Softmax cross-entropy of each positive against the negatives, averaged over positives."""
    lse_neg = torch.logsumexp(neg, dim=-1, keepdim=True)
    return -(pos - torch.logaddexp(pos, lse_neg)).mean()


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
@dataclass
class ClipSet:
    """Clips of some episodes (contiguous per episode): frame indices, spectrograms, frames."""

    names: list[str]  # episode of each clip
    times_s: np.ndarray  # (N,) capture time of each clip's last frame
    frame_keys: np.ndarray  # (N, n_offsets) keys into `frames`
    spec: np.ndarray  # (N, 1, T, F) float32 (raw, then normalised in place)
    frames: dict[int, np.ndarray]  # key -> resized uint8 (H, W, 3)

    def __len__(self) -> int:
        return int(self.spec.shape[0])

    @property
    def episode_start(self) -> np.ndarray:
        """(N,) first row of each clip's episode."""
        return self._bounds[0]

    @property
    def episode_end(self) -> np.ndarray:
        """(N,) one past the last row of each clip's episode."""
        return self._bounds[1]

    @functools.cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.names)
        start = np.zeros(n, dtype=np.int64)
        end = np.full(n, n, dtype=np.int64)
        first = 0
        for i in range(1, n + 1):
            if i == n or self.names[i] != self.names[first]:
                start[first:i], end[first:i] = first, i
                first = i
        return start, end


def _frontend_config(preset: str, metadata: dict[str, Any], frontend: ModuleType) -> Any:
    from ht_service.policy.dataset import _unnormalized, make_frontend_config

    fc = make_frontend_config(SimpleNamespace(audio_preset=preset), metadata, frontend)
    return fc, _unnormalized(fc)


def load_clips(
    paths: list[Path], cfg: AvidConfig, frontend: ModuleType | None = None
) -> tuple[ClipSet, Any]:
    """Cut clips from episode files (one every ``clip_stride`` steps). Returns the clips and the
    frontend config (the first episode's ADC calibration; others must match, as in training)."""
    from ht_service.episodes import EpisodeReader
    from ht_service.imaging import decode_jpeg, resize_short
    from ht_service.policy.dataset import (
        audio_window_ends,
        check_adc_calibration,
        frame_indices_for_steps,
        load_frontend,
    )

    fe = frontend or load_frontend()
    fc = raw_fc = None
    names: list[str] = []
    times: list[np.ndarray] = []
    keys: list[np.ndarray] = []
    specs: list[np.ndarray] = []
    frames: dict[int, np.ndarray] = {}
    base = 0
    for p in paths:
        with EpisodeReader(p) as r:
            if r.n_steps == 0 or r.n_frames == 0:
                log.warning("skipping %s: no steps or no frames", p)
                continue
            if fc is None:
                fc, raw_fc = _frontend_config(cfg.frontend_preset, r.meta["metadata"], fe)
            check_adc_calibration(p, r.meta, fc)
            steps = np.arange(0, r.n_steps, cfg.clip_stride)
            cur, idx = frame_indices_for_steps(
                r.frame_times_s, r.step_times_s[steps], cfg.clip_offsets, cfg.frame_rate_hz
            )
            ends = audio_window_ends(r, cur)
            spec = fe.spectrogram_batch(
                r.audio_for_frontend(fc), r.meta["audio_rate_hz"], raw_fc, ends
            )
            specs.append(np.asarray(spec, dtype=np.float32))
            for fi in np.unique(idx):
                rgb = decode_jpeg(r.jpeg(int(fi)))
                frames[base + int(fi)] = resize_short(rgb, cfg.resize_short)
            keys.append(idx.astype(np.int64) + base)
            times.append(r.frame_times_s[cur].astype(np.float64))
            names += [Path(p).name] * len(steps)
            base += r.n_frames
    if not specs:
        raise ValueError("no clips: every episode was empty")
    clips = ClipSet(
        names=names,
        times_s=np.concatenate(times),
        frame_keys=np.concatenate(keys),
        spec=np.concatenate(specs),
        frames=frames,
    )
    return clips, fc


def _clip_batch(
    clips: ClipSet, rows: np.ndarray, crop: int, aug_p: float, gen: torch.Generator | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T, 3, crop, crop) float 0..255 and (B, 1, T_a, F) for clip ``rows``; with a
    generator, a random crop (shared by the clip's frames) with probability ``aug_p``."""
    out = np.empty((len(rows), clips.frame_keys.shape[1], 3, crop, crop), dtype=np.uint8)
    for i, row in enumerate(rows):
        fs = [clips.frames[int(k)] for k in clips.frame_keys[row]]
        h, w = fs[0].shape[:2]
        top, left = (h - crop) // 2, (w - crop) // 2
        if gen is not None and float(torch.rand((), generator=gen)) < aug_p:
            top = int(torch.randint(0, h - crop + 1, (), generator=gen))
            left = int(torch.randint(0, w - crop + 1, (), generator=gen))
        stack = np.stack([f[top : top + crop, left : left + crop] for f in fs])
        out[i] = stack.transpose(0, 3, 1, 2)
    spec = torch.from_numpy(clips.spec[np.asarray(rows)])
    return torch.from_numpy(out).float(), spec


def _subset(clips: ClipSet, rows: np.ndarray) -> ClipSet:
    return ClipSet(
        names=[clips.names[i] for i in rows],
        times_s=clips.times_s[rows],
        frame_keys=clips.frame_keys[rows],
        spec=clips.spec[rows],
        frames=clips.frames,
    )


# --------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------
def embed(
    model: AvidModel, clips: ClipSet, crop: int, batch: int, dev: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    model.eval()
    vs, as_ = [], []
    with torch.no_grad():
        for s in range(0, len(clips), batch):
            rows = np.arange(s, min(s + batch, len(clips)))
            imgs, spec = _clip_batch(clips, rows, crop, 0.0, None)
            v, a = model(imgs.to(dev), spec.to(dev))
            vs.append(v.cpu())
            as_.append(a.cpu())
    return torch.cat(vs), torch.cat(as_)


def retrieval_accuracy(query: torch.Tensor, keys: torch.Tensor) -> dict[str, float]:
    """Row i of ``query`` should retrieve row i of ``keys`` (cosine similarity): top-1 and
    top-5 accuracy over the N rows, the chance levels, and the median rank (1 = best)."""
    n = int(query.shape[0])
    sim = query @ keys.T
    own = sim.diagonal().unsqueeze(1)
    rank = 1 + (sim > own).sum(1)  # ties count in the query's favour
    k5 = min(5, n)
    return {
        "n": n,
        "top1": float((rank <= 1).float().mean()),
        "top5": float((rank <= k5).float().mean()),
        "chance_top1": 1.0 / n,
        "chance_top5": k5 / n,
        "median_rank": float(rank.float().median()),
    }


def _retrieval(model: AvidModel, held: ClipSet | None, cfg: AvidConfig, dev: torch.device):
    if held is None or len(held) < 2:
        return None
    v, a = embed(model, held, cfg.crop, cfg.batch_size, dev)
    return {"audio_to_video": retrieval_accuracy(a, v), "video_to_audio": retrieval_accuracy(v, a)}


# --------------------------------------------------------------------------------------------
# cross-modal agreement
# --------------------------------------------------------------------------------------------
def cma_positives(bank: MemoryBank, cfg: AvidConfig, chunk: int = 1024) -> torch.Tensor:
    """(n, pos_k) sorted indices of each clip's agreed neighbours (itself excluded)."""
    k = min(cfg.cma_pos_k, bank.n - 1)
    out = []
    for s in range(0, bank.n, chunk):
        sv = bank.video[s : s + chunk] @ bank.video.T
        sa = bank.audio[s : s + chunk] @ bank.audio.T
        sim = {
            "consensus": torch.minimum(sv, sa),
            "union": torch.maximum(sv, sa),
            "video": sv,
            "audio": sa,
        }[cfg.cma_type]
        rows = torch.arange(s, s + sim.shape[0])
        sim[torch.arange(sim.shape[0]), rows] = -math.inf  # never itself
        out.append(torch.topk(sim, k, dim=1).indices.sort(dim=1).values)
    return torch.cat(out)


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------
def _load_init_audio(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """AVID audio weights from a converted encoders file or an AVID-CMA checkpoint."""
    from ht_service.policy.checkpoints import (
        avid_audio_state,
        encoders_file_info,
        load_checkpoint_file,
        load_encoders_file,
    )

    p = Path(path)
    if p.suffix == ".safetensors":
        parts = load_encoders_file(p)
        if "audio_avid" not in parts:
            raise ValueError(f"{p} holds no AVID audio weights (audio_avid.*)")
        return parts["audio_avid"], encoders_file_info(p)["audio"]
    sd = avid_audio_state(load_checkpoint_file(p), str(p))
    from ht_service.policy.checkpoints import _sha256
    from ht_service.policy.provenance import part

    origin = "avid_kinetics" if "kinetics" in p.name.lower() else "avid_audioset"
    return sd, part(origin, file=p.name, sha256=_sha256(p), frontend_trained_on="avid24k")


def init_audio_frontend(path: str | Path) -> str | None:
    """The frontend the ``--init-audio`` weights were trained on (AudioSet AVID: avid24k)."""
    return _load_init_audio(path)[1].get("frontend_trained_on")


def _run_id(out: Path, cfg: AvidConfig, split: dict[str, list[str]]) -> str:
    h = hashlib.sha256(json.dumps([cfg.to_dict(), split], sort_keys=True).encode()).hexdigest()
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return f"avid-{out.name}-{stamp}-{h[:8]}"


def _plot(metrics: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [m for m in metrics if m["epoch"] > 0]
    if not rows:
        return
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    ax1.plot([m["epoch"] for m in rows], [m["loss"] for m in rows], label="total")
    if any("loss_cma" in m for m in rows):
        ax1.plot([m["epoch"] for m in rows], [m.get("loss_xmodal") for m in rows], label="x-modal")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("loss")
    ax1.set_title("AVID pre-training")
    ax1.legend()
    ret = [m for m in metrics if m.get("retrieval")]
    if ret:
        ep = [m["epoch"] for m in ret]
        a2v = [m["retrieval"]["audio_to_video"] for m in ret]
        ax2.plot(ep, [r["top1"] for r in a2v], label="audio->video top-1")
        ax2.plot(ep, [r["top5"] for r in a2v], label="audio->video top-5")
        ax2.axhline(a2v[0]["chance_top1"], color="gray", ls=":", label="chance top-1")
        ax2.axhline(a2v[0]["chance_top5"], color="gray", ls="--", label="chance top-5")
        ax2.set_xlabel("epoch")
        ax2.set_ylabel(f"accuracy among {a2v[0]['n']} held-out clips")
        ax2.set_ylim(0, 1)
        ax2.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def pretrain_avid(
    episodes: Any,
    out: str | Path,
    cfg: AvidConfig | None = None,
    *,
    init_audio: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    device: str | None = None,
    stop_after_epochs: int | None = None,
    frontend: ModuleType | None = None,
) -> dict[str, Any]:
    """AVID (optionally + CMA) on the clips of a folder of episodes into run folder ``out``.

    ``init_audio``: start the audio network from AVID weights (a converted encoders file or the
    AVID-CMA AudioSet checkpoint): fine-tuning. ``resume`` continues from ``out/last.pt`` with
    its saved config. Returns the training record (also ``out/training.json``).
    """
    from ht_service.policy.dataset import load_folder, split_episodes

    out = Path(out)
    last_path = out / "last.pt"
    state: dict[str, Any] | None = None
    if resume:
        state = load_resume_state(out)
        cfg = AvidConfig.from_dict(state["config"])
    cfg = cfg or AvidConfig.paper()
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()

    init_sd, init_info = (None, None)
    if state is None and init_audio is not None:
        init_sd, init_info = _load_init_audio(init_audio)

    paths, bad = load_folder(episodes)
    for err in bad:
        log.warning("skipping unusable episode: %s", err)
    if not paths:
        raise ValueError(f"no usable episodes in {episodes!s} ({len(bad)} unusable)")
    names = [p.name for p in paths]
    if len(set(names)) != len(names):
        raise ValueError("episode file names must be unique")
    if state is not None:
        split = state["split"]
        missing = sorted(set(split["train"] + split["val"]) - set(names))
        if missing:
            raise ValueError(f"--resume: episodes of the original run are missing: {missing}")
    else:
        tr, va = split_episodes(names, cfg.val_fraction, cfg.seed)
        split = {"train": tr, "val": va}
    by_name = dict(zip(names, paths, strict=True))
    train_clips, fc = load_clips([by_name[n] for n in split["train"]], cfg, frontend)
    held = None
    if split["val"]:
        held, _ = load_clips([by_name[n] for n in split["val"]], cfg, frontend)
    n_train_clips_all = len(train_clips)
    if cfg.memory_size is not None and len(train_clips) > cfg.memory_size:
        keep = np.linspace(0, len(train_clips) - 1, cfg.memory_size).round().astype(np.int64)
        train_clips = _subset(train_clips, keep)
    if held is not None and len(held) > cfg.retrieval_n:
        keep = np.linspace(0, len(held) - 1, cfg.retrieval_n).round().astype(np.int64)
        held = _subset(held, keep)
    n = len(train_clips)
    if n < max(2, cfg.batch_size // 4):
        raise ValueError(f"only {n} training clips: record more episodes or lower clip_stride")

    # per-bin audio normalisation from the training clips (as `ht train` computes its own)
    if state is None:
        x = train_clips.spec.reshape(-1, train_clips.spec.shape[-1]).astype(np.float64)
        a_mean = x.mean(0)
        a_std = np.maximum(x.std(0), cfg.audio_std_floor)
    else:
        a_mean = np.asarray(state["audio_mean"])
        a_std = np.asarray(state["audio_std"])
    for cs in (train_clips, held):
        if cs is not None:
            cs.spec = ((cs.spec - a_mean.astype(np.float32)) / a_std.astype(np.float32)).astype(
                np.float32
            )

    torch.manual_seed(cfg.seed)
    model = AvidModel(cfg)
    gen = torch.Generator().manual_seed(cfg.seed)
    bank = MemoryBank(n, int(cfg.proj_dims[-1]), cfg.momentum, gen)
    if init_sd is not None:
        from ht_service.policy.checkpoints import apply_state

        apply_state(model.audio_model, init_sd, f"{init_audio} (AVID audio)")
    model.to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch = 1
    log_z: float | None = None
    positives: torch.Tensor | None = None
    run_id = _run_id(out, cfg, split)
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        bank.load(state["memory"])
        torch.set_rng_state(state["torch_rng"])
        start_epoch = int(state["epoch"]) + 1
        log_z = None if state["log_z"] is None else float(state["log_z"])
        positives = state.get("positives")
        run_id = state["run_id"]
        init_info = state.get("init") or None

    (out / "config.json").write_text(
        json.dumps(
            {
                "avid": cfg.to_dict(),
                "split": split,
                "episodes": str(episodes),
                "run_id": run_id,
                "init_audio": init_info,
            },
            indent=2,
        )
    )
    metrics_path = out / "metrics.jsonl"
    metrics: list[dict[str, Any]] = []
    if metrics_path.exists():
        for line in metrics_path.read_text().splitlines():
            if line.strip() and json.loads(line)["epoch"] < start_epoch:
                metrics.append(json.loads(line))
    if not metrics:
        metrics.append({"epoch": 0, "retrieval": _retrieval(model, held, cfg, dev)})
    metrics_path.write_text("".join(json.dumps(m) + "\n" for m in metrics))

    from tqdm import tqdm

    k = int(cfg.num_negatives)
    t = float(cfg.temperature)
    epoch = start_epoch - 1
    stopped = "epochs"
    for epoch in range(start_epoch, cfg.epochs + 1):
        t0 = time.time()
        use_cma = cfg.cma and epoch >= cfg.cma_start_epoch
        if use_cma and (
            positives is None or (epoch - cfg.cma_start_epoch) % cfg.cma_resample_every == 0
        ):
            positives = cma_positives(bank, cfg)
        model.train()
        egen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
        order = torch.randperm(n, generator=egen).numpy()
        steps = n // cfg.batch_size if n >= cfg.batch_size else 1  # BatchNorm needs > 1 sample
        sums = {"loss": 0.0, "loss_xmodal": 0.0, "loss_cma": 0.0}
        bar = tqdm(range(steps), desc=f"avid {epoch}/{cfg.epochs}", disable=not progress,
                   leave=False, file=sys.stderr)  # fmt: skip
        for s in bar:
            rows = order[s * cfg.batch_size : (s + 1) * cfg.batch_size]
            imgs, spec = _clip_batch(train_clips, rows, cfg.crop, cfg.aug_p, egen)
            v, a = model(imgs.to(dev), spec.to(dev))
            y = torch.from_numpy(rows)
            k_same = round(cfg.same_episode_negatives * k)
            neg = sample_excluding(y.unsqueeze(1), n, k - k_same, egen)
            if k_same:
                same = same_episode_negatives(y, train_clips, k_same, cfg.same_episode_gap_s, egen)
                neg = torch.cat([neg, same], 1)
            mv, ma = bank.video.to(dev), bank.audio.to(dev)
            # cross-modal instance discrimination: video vs audio memories, and the reverse
            v2a_pos = (v * ma[y]).sum(1, keepdim=True) / t
            v2a_neg = torch.einsum("bd,bkd->bk", v, ma[neg]) / t
            a2v_pos = (a * mv[y]).sum(1, keepdim=True) / t
            a2v_neg = torch.einsum("bd,bkd->bk", a, mv[neg]) / t
            if cfg.loss == "nce":
                if log_z is None:  # AVID: Z = mean exp(negative score) of the first batch
                    with torch.no_grad():
                        log_z = float(torch.logsumexp(v2a_neg.flatten(), 0)) - math.log(
                            v2a_neg.numel()
                        )
                xm = 0.5 * (
                    nce_loss(v2a_pos, v2a_neg, log_z, k) + nce_loss(a2v_pos, a2v_neg, log_z, k)
                )
            else:
                xm = 0.5 * (info_nce_loss(v2a_pos, v2a_neg) + info_nce_loss(a2v_pos, a2v_neg))
            if cfg.in_batch_weight > 0:
                xm = xm + cfg.in_batch_weight * in_batch_loss(v, a, t)
            loss = xm
            cma_l = torch.zeros(())
            if use_cma and positives is not None:
                pos = positives[y]
                excl = torch.cat([pos, y.unsqueeze(1)], 1).sort(1).values
                kw = int(cfg.cma_num_negatives_within)
                wneg = sample_excluding(excl, n, kw, egen)
                v2v_pos = torch.einsum("bd,bkd->bk", v, mv[pos]) / t
                v2v_neg = torch.einsum("bd,bkd->bk", v, mv[wneg]) / t
                a2a_pos = torch.einsum("bd,bkd->bk", a, ma[pos]) / t
                a2a_neg = torch.einsum("bd,bkd->bk", a, ma[wneg]) / t
                if cfg.loss == "nce":
                    assert log_z is not None
                    cma_l = 0.5 * (
                        nce_loss(v2v_pos, v2v_neg, log_z, kw)
                        + nce_loss(a2a_pos, a2a_neg, log_z, kw)
                    )
                else:
                    cma_l = 0.5 * (
                        info_nce_loss(v2v_pos, v2v_neg) + info_nce_loss(a2a_pos, a2a_neg)
                    )
                loss = 0.5 * xm + 0.5 * cma_l  # AVID-CMA: InstX and PosW, equal weights
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            bank.update(y, v, a)
            sums["loss"] += float(loss.detach())
            sums["loss_xmodal"] += float(xm.detach())
            sums["loss_cma"] += float(cma_l.detach())
            bar.set_postfix(loss=f"{sums['loss'] / (s + 1):.4f}")
        bar.close()
        row: dict[str, Any] = {
            "epoch": epoch,
            "loss": sums["loss"] / steps,
            "loss_xmodal": sums["loss_xmodal"] / steps,
            "cma": bool(use_cma),
            "retrieval": _retrieval(model, held, cfg, dev),
            "time_s": round(time.time() - t0, 3),
        }
        if use_cma:
            row["loss_cma"] = sums["loss_cma"] / steps
        metrics.append(row)
        with open(metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        atomic_torch_save(
            {
                "format": AVID_FORMAT,
                "epoch": epoch,
                "config": cfg.to_dict(),
                "model": {kk: vv.detach().cpu() for kk, vv in model.state_dict().items()},
                "optimizer": opt.state_dict(),
                "memory": bank.state(),
                "torch_rng": torch.get_rng_state(),
                "log_z": log_z,
                "positives": positives,
                "split": split,
                "audio_mean": torch.from_numpy(np.asarray(a_mean, dtype=np.float64)),
                "audio_std": torch.from_numpy(np.asarray(a_std, dtype=np.float64)),
                "run_id": run_id,
                "init": init_info,
            },
            last_path,
        )
        if progress:
            r = row["retrieval"]
            extra = ""
            if r:
                a2v = r["audio_to_video"]
                extra = (f"  a->v top-1 {a2v['top1']:.3f} top-5 {a2v['top5']:.3f} "
                         f"(chance {a2v['chance_top1']:.3f}/{a2v['chance_top5']:.3f})")  # fmt: skip
            print(f"epoch {epoch}: loss {row['loss']:.4f}{extra}", file=sys.stderr)
        if stop_after_epochs is not None and epoch - start_epoch + 1 >= stop_after_epochs:
            stopped = "interrupted"
            break
    _plot(metrics, out / "loss.png")

    audio_state = {kk: vv.detach().cpu() for kk, vv in model.audio_model.state_dict().items()}
    record = {
        "run_id": run_id,
        "objective": "AVID-CMA" if cfg.cma else "Cross-AVID",
        "epochs_completed": epoch,
        "stopped": stopped,
        "final_loss": metrics[-1].get("loss"),
        "n_train_episodes": len(split["train"]),
        "n_val_episodes": len(split["val"]),
        "n_train_clips": n,
        "n_train_clips_before_memory_limit": n_train_clips_all,
        "n_retrieval_clips": 0 if held is None else len(held),
        "retrieval_before": metrics[0].get("retrieval"),
        "retrieval_after": metrics[-1].get("retrieval"),
        "frontend": fc.name,
        "init_audio": init_info,
        "skipped_episodes": bad,
        "device": str(dev),
        "torch": torch.__version__,
        "wall_s": round(time.time() - t_start, 3),
    }
    atomic_torch_save(
        {
            "format": AVID_FORMAT,
            "version": 1,
            "config": cfg.to_dict(),
            "model": {kk: vv.detach().cpu() for kk, vv in model.state_dict().items()},
            "run_id": run_id,
            "frontend": fc.name,
        },
        out / "avid.pt",
    )
    write_encoders(out / "encoders.safetensors", audio_state, cfg, record, init_info)
    (out / "training.json").write_text(json.dumps(record, indent=2))
    return record


def write_encoders(
    path: Path,
    audio_state: dict[str, torch.Tensor],
    cfg: AvidConfig,
    record: dict[str, Any],
    init_info: dict[str, Any] | None,
) -> None:
    """The audio encoder as an ``ht train --encoders`` file, with its provenance."""
    from safetensors.torch import save_file

    from ht_service.policy.checkpoints import ENCODERS_FORMAT

    meta = {
        "format": ENCODERS_FORMAT,
        "version": "1",
        "audio_avid_origin": "avid_in_domain",
        "audio_avid_source": f"ht pretrain avid run {record['run_id']}",
        "audio_avid_run_id": str(record["run_id"]),
        "audio_avid_frontend": str(record["frontend"]),
        "audio_avid_width": str(cfg.audio_width),
        "audio_avid_objective": str(record["objective"]),
    }
    if init_info:
        meta["audio_avid_init"] = json.dumps(init_info, sort_keys=True)
    tensors = {f"audio_avid.{k}": v.contiguous() for k, v in audio_state.items()}
    tmp = path.with_name(path.name + ".partial")
    save_file(tensors, str(tmp), metadata=meta)
    tmp.replace(path)


def config_with(cfg: AvidConfig, **changes: Any) -> AvidConfig:
    return dataclasses.replace(cfg, **changes)
