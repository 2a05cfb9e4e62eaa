"""Model and training configuration: every number of the method is a field here (no torch).

`ModelConfig.paper()` follows the paper's network (about 20 M parameters; docs/training.md,
"The network");
`ModelConfig.tiny()` keeps the same topology with narrow layers and 64-pixel images so it trains in
seconds on a CPU and exports to a bundle of a few hundred kB.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Self

from ht_service.imaging import ImageSpec

__all__ = [
    "AUDIO_PRETRAINED_VARIANTS",
    "DEFAULT_VARIANT",
    "VARIANTS",
    "AvidConfig",
    "ByolConfig",
    "ModelConfig",
    "TrainConfig",
]

VARIANTS = ("avid", "scratch", "vision_only", "byola", "frozen_audio", "mlp_fusion")
# Variants whose name promises a pretrained AVID audio encoder: training them without one is an
# error (the `scratch` variant is the same network with a random audio encoder).
AUDIO_PRETRAINED_VARIANTS = ("avid", "frozen_audio")
DEFAULT_VARIANT = "scratch"


def _from_dict(cls, d: dict[str, Any]):
    if not isinstance(d, dict):
        raise TypeError(f"{cls.__name__}.from_dict expects a dict, got {type(d).__name__}")
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {unknown}")
    kwargs: dict[str, Any] = {}
    for k, v in d.items():
        if k == "image":
            kwargs[k] = ImageSpec.from_dict(v)
        elif isinstance(v, list):
            kwargs[k] = tuple(v)
        else:
            kwargs[k] = v
    return cls(**kwargs)


def _to_dict(obj) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, ImageSpec):
            v = {"resize_short": v.resize_short, "crop": v.crop}
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


class _ConfigMixin:
    """What every config shares: a preset by name and the JSON-able dict round trip."""

    @classmethod
    def named(cls, name: str, **overrides: Any) -> Self:
        if name == "paper":
            return cls.paper(**overrides)
        if name == "tiny":
            return cls.tiny(**overrides)
        raise ValueError(f"config name must be 'paper' or 'tiny', got {name!r}")

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Self:
        return _from_dict(cls, d)


@dataclass(frozen=True)
class ModelConfig(_ConfigMixin):
    """The policy network and its inputs."""

    variant: str = DEFAULT_VARIANT
    # outputs
    horizon: int = 8  # H predicted actions (must cover h + serving latency in steps)
    default_h: int = 2  # actions executed before re-planning
    action_dim: int = 6
    control_rate_hz: float = 30.0
    # inputs
    frame_offsets: tuple[int, ...] = (-45, -30, -15, 0)  # in frames at frame_rate_hz
    frame_rate_hz: float = 30.0
    image: ImageSpec = field(default_factory=ImageSpec)
    frontend_preset: str = "paper16k"  # audio features (ht_service.frontend preset)
    byola_frontend_preset: str = "byola16k"  # used instead when variant == "byola"
    # vision encoder: R3M ResNet-18 (torchvision layout); width 64 is the real network
    vision_width: int = 64
    # audio encoder: AVID Conv2D depth 10; width 64 is the real network (64-64-128-256-512)
    audio_width: int = 64
    # BYOL-A AudioNTT2020 encoder (variant byola)
    byola_channels: int = 64
    byola_dim: int = 2048
    byola_dropout: float = 0.3
    byola_n_mels: int = 64
    # fusion
    embed_dim: int = 512  # token width d (encoder outputs are projected to it if they differ)
    n_heads: int = 8
    ff_expansion: int = 1
    n_layers: int = 1
    head_hidden: int = 512
    dropout: float = 0.5  # on the linear layers of the head and the transformer block
    mlp_fusion_hidden: int | None = None  # None: sized to match the transformer's parameters

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        for name in (
            "horizon",
            "default_h",
            "action_dim",
            "vision_width",
            "audio_width",
            "byola_channels",
            "byola_dim",
            "byola_n_mels",
            "embed_dim",
            "n_heads",
            "ff_expansion",
            "n_layers",
            "head_hidden",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"ModelConfig.{name} must be a positive int, got {v!r}")
        for name in ("control_rate_hz", "frame_rate_hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
                raise ValueError(f"ModelConfig.{name} must be a positive number, got {v!r}")
        if self.default_h > self.horizon:
            raise ValueError(
                f"default_h ({self.default_h}) must not exceed horizon ({self.horizon})"
            )
        if self.embed_dim % self.n_heads:
            raise ValueError(
                f"embed_dim ({self.embed_dim}) must be divisible by n_heads ({self.n_heads})"
            )
        if not self.frame_offsets or any(not isinstance(o, int) for o in self.frame_offsets):
            raise ValueError(f"frame_offsets must be ints, got {self.frame_offsets!r}")
        if list(self.frame_offsets) != sorted(self.frame_offsets) or self.frame_offsets[-1] > 0:
            raise ValueError(
                f"frame_offsets must be increasing and end at or before 0, got {self.frame_offsets}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if self.byola_n_mels % 8:
            raise ValueError(f"byola_n_mels must be a multiple of 8, got {self.byola_n_mels}")

    # -- presets ---------------------------------------------------------------------------
    @classmethod
    def paper(cls, variant: str = DEFAULT_VARIANT, **overrides: Any) -> ModelConfig:
        return cls(variant=variant, **overrides)

    @classmethod
    def tiny(cls, variant: str = DEFAULT_VARIANT, **overrides: Any) -> ModelConfig:
        base = dict(
            image=ImageSpec(resize_short=72, crop=64),
            vision_width=8,
            audio_width=8,
            byola_channels=8,
            byola_dim=64,
            embed_dim=64,
            n_heads=4,
            head_hidden=64,
            dropout=0.1,
        )
        base.update(overrides)
        return cls(variant=variant, **base)

    @classmethod
    def named(cls, name: str, variant: str = DEFAULT_VARIANT, **overrides: Any) -> ModelConfig:
        if name == "paper":
            return cls.paper(variant, **overrides)
        if name == "tiny":
            return cls.tiny(variant, **overrides)
        raise ValueError(f"config name must be 'paper' or 'tiny', got {name!r}")

    # -- derived ---------------------------------------------------------------------------
    @property
    def has_audio(self) -> bool:
        return self.variant != "vision_only"

    @property
    def n_tokens(self) -> int:
        return len(self.frame_offsets) + (1 if self.has_audio else 0)

    @property
    def n_frames_in(self) -> int:
        return len(self.frame_offsets)

    @property
    def audio_preset(self) -> str:
        return self.byola_frontend_preset if self.variant == "byola" else self.frontend_preset

    @property
    def vision_dim(self) -> int:
        return 8 * self.vision_width  # ResNet-18's last stage has 8x the stem width

    @property
    def audio_dim(self) -> int:
        return 8 * self.audio_width  # AVID Conv2D's last block has 8x the stem width

    def replace(self, **changes: Any) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


@dataclass(frozen=True)
class TrainConfig(_ConfigMixin):
    """Behaviour-cloning recipe. Defaults are the paper's."""

    batch_size: int = 64
    epochs: int = 100
    patience: int = 15  # early stopping on validation loss
    lr: float = 1e-3  # Adam, cosine-annealed to eta_min over `epochs`
    eta_min: float = 0.0
    weight_decay: float = 0.0
    val_fraction: float = 0.2  # share of episodes held out (split by episode)
    min_val_episodes: int = 1
    # use only this many of the training-split episodes (seeded subset): the paper's data
    # ablations (50 % of the demonstrations) without moving files; None = all
    max_train_episodes: int | None = None
    seed: int = 0
    # samples are every n-th control step of each episode (train and validation alike); the
    # targets still hold every step's actions. 1 = every step (the paper); consecutive 30 Hz
    # steps are near-duplicates, so a stride cuts the epoch cost about n-fold on a slow machine
    step_stride: int = 1
    grad_clip: float | None = None
    num_threads: int | None = None  # torch CPU threads (None: torch's default)
    frame_cache_bytes: int = 8 << 30  # decoded, resized frames kept in memory up to this
    decode_threads: int = 4
    # an action dim that (nearly) never varies in the demos gets this std instead (m, m, m,
    # rad, rad, rad): small, so the net's residual output there stays a negligible motion
    action_std_floor: tuple[float, ...] = (1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3)
    audio_std_floor: float = 1e-3
    # image augmentation, applied to a whole sample (its 4 frames alike) with probability aug_p:
    # a random crop instead of the centre crop, and ColorJitter(brightness, contrast, saturation,
    # hue)
    aug_p: float = 0.5
    color_jitter: tuple[float, float, float, float] = (0.3, 0.3, 0.1, 0.2)

    def __post_init__(self) -> None:
        for name in ("batch_size", "epochs", "patience", "step_stride"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"TrainConfig.{name} must be a positive int, got {v!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr!r}")
        if not 0.0 <= self.aug_p <= 1.0 or len(self.color_jitter) != 4:
            raise ValueError(f"aug_p/color_jitter invalid: {self.aug_p!r}, {self.color_jitter!r}")

    @classmethod
    def paper(cls, **overrides: Any) -> TrainConfig:
        return cls(**overrides)

    @classmethod
    def tiny(cls, **overrides: Any) -> TrainConfig:
        base = dict(batch_size=16, epochs=10, patience=10, lr=3e-3)
        base.update(overrides)
        return cls(**base)


@dataclass(frozen=True)
class ByolConfig(_ConfigMixin):
    """BYOL-A in-domain pre-training. Defaults: BYOL-A v1 (and the paper's batch 1024)."""

    epochs: int = 100
    batch_size: int = 1024
    lr: float = 3e-4
    seed: int = 42
    feature_d: int = 2048
    channels: int = 64
    n_mels: int = 64
    proj_size: int = 256
    proj_dim: int = 4096
    ema_decay: float = 0.99
    mixup_ratio: float = 0.4
    mixup_memory: int = 2048
    virtual_crop_scale: tuple[float, float] = (1.0, 1.5)
    freq_scale: tuple[float, float] = (0.6, 1.5)
    time_scale: tuple[float, float] = (0.6, 1.5)
    running_norm_epochs: int = 10  # running normalisation is updated for this many epochs
    log_eps: float = 1.1920928955078125e-07  # float32 eps, as BYOL-A's log(x + eps)
    frontend_preset: str = "byola16k"
    window_stride: int = 1  # one window every this many control steps of every episode
    num_threads: int | None = None

    @classmethod
    def paper(cls, **overrides: Any) -> ByolConfig:
        return cls(**overrides)

    @classmethod
    def tiny(cls, **overrides: Any) -> ByolConfig:
        base = dict(
            epochs=2, batch_size=32, feature_d=64, channels=8, proj_size=32, proj_dim=64,
            mixup_memory=64,
        )  # fmt: skip
        base.update(overrides)
        return cls(**base)


@dataclass(frozen=True)
class AvidConfig(_ConfigMixin):
    """AVID cross-modal instance discrimination (``ht pretrain avid``; docs/training.md).

    Defaults follow AVID-CMA's ``configs/main/avid/audioset/Cross-N1024.yaml`` (Morgado et al.,
    CVPR 2021): Adam lr 5e-4, weight decay 1e-5, projection heads 512-512-128, 1024 negatives
    drawn from memory banks updated with momentum 0.5, temperature 0.07, NCE with a partition
    function fixed from the first batch, 2 s of audio against a short video clip (8 frames).
    The visual network is a small R(2+1)D (docs/training.md), not AVID's R(2+1)D-18.
    """

    epochs: int = 40
    batch_size: int = 64  # AVID: 160 per 8 GPUs; 64 fits one machine
    lr: float = 5e-4
    weight_decay: float = 1e-5
    seed: int = 0
    # networks
    audio_width: int = 64  # AVID Conv2D depth 10, the policy's audio encoder (64: the real one)
    video_width: int = 32  # small R(2+1)D stem width (stages w, 2w, 4w, 8w)
    proj_dims: tuple[int, ...] = (512, 512, 128)  # AVID's heads: Linear-ReLU-Linear-ReLU-Linear
    # the objective
    num_negatives: int = 1024
    momentum: float = 0.5  # memory-bank EMA: slot <- normalise(m * slot + (1 - m) * embedding)
    temperature: float = 0.07
    loss: str = "nce"  # "nce" (AVID's) or "infonce" (softmax over the positive and negatives)
    # memory bank: one slot per training clip; more clips than this are subsampled evenly
    memory_size: int | None = None
    # share of the negatives drawn from the clip's own episode, at least same_episode_gap_s
    # away in time (0: AVID's uniform negatives). Between episodes, per-episode looks (colours)
    # and sound (room, microphone gains) are drawn independently, and a few dozen episodes let
    # the networks pair them up by memorising; negatives from the same episode leave only what
    # sight and sound share over time (motion, contact) to tell clips apart
    same_episode_negatives: float = 0.0
    same_episode_gap_s: float = 1.0
    # weight of an extra symmetric InfoNCE among the batch's current embeddings (0: AVID's
    # memory-bank loss alone). A memory slot is refreshed once per epoch, so on a few hundred
    # clips the bank lags the networks for many epochs; the in-batch term gives both networks
    # a gradient from the first step
    in_batch_weight: float = 0.0
    # cross-modal agreement (AVID-CMA): from epoch cma_start_epoch, add within-modal
    # discrimination of each clip's pos_k agreed neighbours (consensus of audio and video
    # similarity in the memory banks) against num_negatives_within negatives
    cma: bool = False
    cma_start_epoch: int = 1
    cma_pos_k: int = 32
    cma_num_negatives_within: int = 64
    cma_type: str = "consensus"  # consensus | union | video | audio
    cma_resample_every: int = 10  # epochs between re-computing the agreements
    # data
    frontend_preset: str = "paper16k"  # the policy's default; avid24k for AudioSet weights
    clip_offsets: tuple[int, ...] = (-56, -48, -40, -32, -24, -16, -8, 0)  # frames at 30 Hz
    frame_rate_hz: float = 30.0
    resize_short: int = 128
    crop: int = 112
    clip_stride: int = 15  # one clip every this many control steps of every episode
    val_fraction: float = 0.2  # held-out episodes (retrieval check), split by episode
    retrieval_n: int = 100  # held-out clips the retrieval check ranks among (evenly spaced)
    aug_p: float = 0.5  # random crop (one per clip) instead of the centre crop
    audio_std_floor: float = 1e-3
    num_threads: int | None = None

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "audio_width", "video_width", "num_negatives",
                     "clip_stride", "retrieval_n", "cma_pos_k", "cma_num_negatives_within",
                     "cma_start_epoch", "cma_resample_every", "resize_short", "crop"):  # fmt: skip
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"AvidConfig.{name} must be a positive int, got {v!r}")
        if self.batch_size < 2:
            raise ValueError("AvidConfig.batch_size must be at least 2 (BatchNorm)")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"AvidConfig.momentum must be in [0, 1), got {self.momentum!r}")
        if not self.temperature > 0:
            raise ValueError(f"AvidConfig.temperature must be positive, got {self.temperature!r}")
        if self.loss not in ("nce", "infonce"):
            raise ValueError(f"AvidConfig.loss must be 'nce' or 'infonce', got {self.loss!r}")
        if self.cma_type not in ("consensus", "union", "video", "audio"):
            raise ValueError(f"AvidConfig.cma_type: unknown {self.cma_type!r}")
        if self.memory_size is not None and self.memory_size < 2:
            raise ValueError(f"AvidConfig.memory_size must be >= 2, got {self.memory_size!r}")
        if not self.proj_dims or any(int(d) <= 0 for d in self.proj_dims):
            raise ValueError(f"AvidConfig.proj_dims must be positive ints, got {self.proj_dims}")
        offs = self.clip_offsets
        if not offs or list(offs) != sorted(offs) or offs[-1] > 0:
            raise ValueError(f"clip_offsets must be increasing and end at or before 0: {offs}")
        if self.crop > self.resize_short:
            raise ValueError(f"crop ({self.crop}) must not exceed resize_short")
        if self.in_batch_weight < 0:
            raise ValueError(f"in_batch_weight must be >= 0, got {self.in_batch_weight!r}")
        if not 0.0 <= self.same_episode_negatives <= 1.0 or self.same_episode_gap_s < 0:
            raise ValueError("same_episode_negatives must be in [0, 1], same_episode_gap_s >= 0")
        if not 0.0 <= self.val_fraction < 1.0 or not 0.0 <= self.aug_p <= 1.0:
            raise ValueError("val_fraction must be in [0, 1) and aug_p in [0, 1]")

    @classmethod
    def paper(cls, **overrides: Any) -> AvidConfig:
        return cls(**overrides)

    @classmethod
    def tiny(cls, **overrides: Any) -> AvidConfig:
        """Seconds on a CPU: the policy's tiny audio width (8), so the output loads into
        ``ModelConfig.tiny()``; 4 frames at 64 pixels."""
        base = dict(
            epochs=4, batch_size=32, lr=3e-3, audio_width=8, video_width=8, proj_dims=(64, 32),
            num_negatives=64, clip_offsets=(-45, -30, -15, 0), resize_short=72, crop=64,
            clip_stride=10, retrieval_n=32,
        )  # fmt: skip
        base.update(overrides)
        return cls(**base)
