"""The audio-visual policy: encoders -> 5 tokens -> one pre-LN transformer block -> MLP -> H x 6.

The three parts export separately (``vision_encoder``, ``audio_encoder``, ``fusion_head``), so a
server can embed each camera frame once and reuse it for the four frame offsets.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ht_service.policy.config import ModelConfig
from ht_service.policy.encoders import AVIDAudioEncoder, ByolaAudioEncoder, R3MVisionEncoder

__all__ = ["FusionHead", "PolicyNet", "PreLNBlock", "count_parameters"]


class PreLNBlock(nn.Module):
    """One pre-LayerNorm transformer encoder block (self-attention + ReLU feed-forward).

    Written with plain ops (no fused kernels) so it exports to ONNX exactly; its parameter count
    equals ``nn.TransformerEncoderLayer(d, heads, d * expansion, norm_first=True)``.
    """

    def __init__(self, d: int, n_heads: int, ff_expansion: int, dropout: float) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.ff1 = nn.Linear(d, d * ff_expansion)
        self.ff2 = nn.Linear(d * ff_expansion, d)
        self.attn_drop = nn.Dropout(dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        h = self.n_heads
        q, k, v = self.qkv(self.ln1(x)).reshape(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4)
        att = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(d // h))
        att = self.attn_drop(att.softmax(dim=-1))
        y = (att @ v).transpose(1, 2).reshape(b, n, d)
        x = x + self.drop(self.out(y))
        y = self.ff2(self.drop(torch.relu(self.ff1(self.ln2(x)))))
        return x + self.drop(y)


def _block_params(d: int, ff_expansion: int) -> int:
    f = d * ff_expansion
    return 4 * d * d + 4 * d + 2 * d * f + f + d + 4 * d


class FusionHead(nn.Module):
    """(B, n_frames, E_v) frame embeddings [+ (B, E_a) audio embedding] -> (B, H, 6)."""

    def __init__(self, cfg: ModelConfig, vision_dim: int, audio_dim: int | None) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.cfg = cfg
        self.n_frames = cfg.n_frames_in
        self.has_audio = cfg.has_audio
        n = cfg.n_tokens
        self.vision_proj = nn.Identity() if vision_dim == d else nn.Linear(vision_dim, d)
        self.audio_proj: nn.Module | None = None
        if self.has_audio:
            if audio_dim is None:
                raise ValueError(f"variant {cfg.variant!r} needs an audio embedding size")
            self.audio_proj = nn.Identity() if audio_dim == d else nn.Linear(audio_dim, d)
        self.pos_emb = nn.Parameter(torch.randn(n, d) * 0.02)  # learned, one per token
        out = cfg.horizon * cfg.action_dim
        p = cfg.dropout
        if cfg.variant == "mlp_fusion":
            self.blocks = nn.ModuleList()
            h1 = cfg.mlp_fusion_hidden or self.matched_mlp_hidden(cfg)
            self.mlp = nn.Sequential(
                nn.Linear(n * d, h1), nn.ReLU(), nn.Dropout(p),
                nn.Linear(h1, cfg.head_hidden), nn.ReLU(), nn.Dropout(p),
                nn.Linear(cfg.head_hidden, out),
            )  # fmt: skip
        else:
            self.blocks = nn.ModuleList(
                PreLNBlock(d, cfg.n_heads, cfg.ff_expansion, p) for _ in range(cfg.n_layers)
            )
            self.mlp = nn.Sequential(
                nn.Linear(n * d, cfg.head_hidden), nn.ReLU(), nn.Dropout(p),
                nn.Linear(cfg.head_hidden, out),
            )  # fmt: skip

    @staticmethod
    def matched_mlp_hidden(cfg: ModelConfig) -> int:
        """Width of the extra MLP layer that gives the transformer variant's parameter count."""
        d, n, hid = cfg.embed_dim, cfg.n_tokens, cfg.head_hidden
        p_blocks = cfg.n_layers * _block_params(d, cfg.ff_expansion)
        # n*d*h1 + h1 + h1*hid + hid == p_blocks + n*d*hid + hid
        return max(1, round((p_blocks + n * d * hid) / (n * d + 1 + hid)))

    def tokens(self, frame_emb: torch.Tensor, audio_emb: torch.Tensor | None) -> torch.Tensor:
        """Fused output tokens (B, n_tokens, d): what the MLP reads (and t-SNE embeds)."""
        if frame_emb.ndim != 3 or frame_emb.shape[1] != self.n_frames:
            raise ValueError(
                f"frame_emb must be (B, {self.n_frames}, E), got {tuple(frame_emb.shape)}"
            )
        parts = [self.vision_proj(frame_emb)]
        if self.has_audio:
            if audio_emb is None or audio_emb.ndim != 2:
                raise ValueError(
                    f"audio_emb must be (B, E) for this variant, got "
                    f"{None if audio_emb is None else tuple(audio_emb.shape)}"
                )
            assert self.audio_proj is not None
            parts.append(self.audio_proj(audio_emb)[:, None, :])
        x = torch.cat(parts, dim=1) + self.pos_emb
        for blk in self.blocks:
            x = blk(x)
        return x

    def forward(
        self, frame_emb: torch.Tensor, audio_emb: torch.Tensor | None = None
    ) -> torch.Tensor:
        x = self.tokens(frame_emb, audio_emb)
        y = self.mlp(x.flatten(1))
        return y.view(-1, self.cfg.horizon, self.cfg.action_dim)


class PolicyNet(nn.Module):
    """The full policy. ``forward(images (B, F, 3, S, S) 0..255, spec (B, 1, T, F))``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.vision_encoder = R3MVisionEncoder(cfg.vision_width)
        self.audio_encoder: nn.Module | None
        if not cfg.has_audio:
            self.audio_encoder = None
            audio_dim = None
        elif cfg.variant == "byola":
            self.audio_encoder = ByolaAudioEncoder(
                out_dim=cfg.embed_dim,
                n_mels=cfg.byola_n_mels,
                d=cfg.byola_dim,
                channels=cfg.byola_channels,
                dropout=cfg.byola_dropout,
            )
            audio_dim = cfg.embed_dim
        else:
            self.audio_encoder = AVIDAudioEncoder(cfg.audio_width)
            audio_dim = self.audio_encoder.out_dim
        self.fusion_head = FusionHead(cfg, self.vision_encoder.out_dim, audio_dim)
        if cfg.variant == "frozen_audio":
            assert self.audio_encoder is not None
            for p in self.audio_encoder.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> PolicyNet:
        super().train(mode)
        if self.cfg.variant == "frozen_audio" and self.audio_encoder is not None:
            self.audio_encoder.eval()  # frozen means BN statistics too
        return self

    def encode(
        self, images: torch.Tensor, spec: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if images.ndim != 5:
            raise ValueError(f"images must be (B, frames, 3, S, S), got {tuple(images.shape)}")
        b, f = images.shape[:2]
        frame_emb = self.vision_encoder(images.flatten(0, 1)).view(b, f, -1)
        audio_emb = None
        if self.audio_encoder is not None:
            if spec is None:
                raise ValueError(f"variant {self.cfg.variant!r} needs a spectrogram")
            audio_emb = self.audio_encoder(spec)
        return frame_emb, audio_emb

    def forward(self, images: torch.Tensor, spec: torch.Tensor | None = None) -> torch.Tensor:
        return self.fusion_head(*self.encode(images, spec))

    def embed(self, images: torch.Tensor, spec: torch.Tensor | None = None) -> torch.Tensor:
        """Concatenated transformer output tokens (B, n_tokens * d), for analysis."""
        return self.fusion_head.tokens(*self.encode(images, spec)).flatten(1)


def count_parameters(net: PolicyNet) -> dict[str, int]:
    def n(m: nn.Module | None, trainable: bool = False) -> int:
        if m is None:
            return 0
        return sum(p.numel() for p in m.parameters() if p.requires_grad or not trainable)

    return {
        "vision_encoder": n(net.vision_encoder),
        "audio_encoder": n(net.audio_encoder),
        "fusion_head": n(net.fusion_head),
        "total": n(net),
        "trainable": n(net, trainable=True),
    }
