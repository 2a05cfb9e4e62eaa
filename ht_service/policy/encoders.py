"""The three encoders, with parameter names matching the published checkpoints.

* :class:`R3MVisionEncoder`: ResNet-18 trunk (torchvision layout, ``fc`` removed) under
  ``convnet.``, as in R3M's ``module.convnet.*``. Input RGB in 0..255; it divides by 255 and
  applies the ImageNet mean/std itself (R3M's convention: feeding 0..1 gives near-constant
  features). Width 64 is torchvision's real resnet18; other widths are the same topology narrowed
  (for the tiny config).
* :class:`AVIDAudioEncoder`: AVID-CMA's ``Conv2D`` (depth 10), layer for layer: a 7x7/2 stem and
  four plain (non-residual) blocks, adaptive max pool. Keys ``conv1.0``, ``blockN.conv1/bn1/
  conv2/bn2`` as in ``module.audio_model.*``. Input (N, 1, T, F), time first.
* :class:`ByolaAudioEncoder`: BYOL-A's AudioNTT2020 (``features.*``, ``fc.*``), max+mean time
  pooling, plus a linear projection to the token width (``proj``). Its input is our (N, 1, T, F)
  spectrogram; it is transposed to BYOL-A's (N, 1, F, T) inside.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "AVIDAudioEncoder",
    "ByolaAudioEncoder",
    "ByolaNTT2020",
    "R3MVisionEncoder",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class _BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock (same parameter names), any width."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class _NarrowResNet18(nn.Module):
    """ResNet-18 with stem width ``w`` (torchvision's parameter names; no fc)."""

    def __init__(self, w: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = (w, 2 * w, 4 * w, 8 * w)
        cin = w
        for i, cout in enumerate(widths):
            stride = 1 if i == 0 else 2
            setattr(self, f"layer{i + 1}", nn.Sequential(_BasicBlock(cin, cout, stride),
                                                         _BasicBlock(cout, cout, 1)))  # fmt: skip
            cin = cout
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)


class R3MVisionEncoder(nn.Module):
    """(N, 3, S, S) float RGB in 0..255 -> (N, 8 * width)."""

    def __init__(self, width: int = 64) -> None:
        super().__init__()
        if width == 64:
            import torchvision

            net = torchvision.models.resnet18(weights=None)
            net.fc = nn.Identity()
            self.convnet = net
        else:
            self.convnet = _NarrowResNet18(width)
        self.out_dim = 8 * width
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * 255.0, False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * 255.0, False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        # (x / 255 - mean) / std, folded into one affine step on the 0..255 input
        return self.convnet((images - self.mean) / self.std)


class _AVIDBlock(nn.Module):
    """AVID's Basic2DBlock: [conv3x3/s, BN, ReLU, conv3x3, BN, ReLU], no residual."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(x)))


class AVIDAudioEncoder(nn.Module):
    """AVID Conv2D depth 10: (N, 1, T, F) -> (N, 8 * width). Width 64 is the real network."""

    def __init__(self, width: int = 64) -> None:
        super().__init__()
        w = width
        self.conv1 = nn.Sequential(
            nn.Conv2d(1, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)
        )
        self.block1 = _AVIDBlock(w, w, 2)
        self.block2 = _AVIDBlock(w, 2 * w, 2)
        self.block3 = _AVIDBlock(2 * w, 4 * w, 2)
        self.block4 = _AVIDBlock(4 * w, 8 * w, 1)
        self.pool = nn.AdaptiveMaxPool2d(1)
        self.out_dim = 8 * w

    def forward(self, spec: torch.Tensor) -> torch.Tensor:
        x = self.conv1(spec)
        x = self.block4(self.block3(self.block2(self.block1(x))))
        return torch.flatten(self.pool(x), 1)


class ByolaNTT2020(nn.Module):
    """BYOL-A's AudioNTT2020 on BYOL-A's layout (N, 1, n_mels, T) -> (N, d)."""

    def __init__(
        self, n_mels: int = 64, d: int = 2048, channels: int = 64, dropout: float = 0.3
    ) -> None:
        super().__init__()
        c = channels
        layers: list[nn.Module] = []
        cin = 1
        for _ in range(3):
            layers += [nn.Conv2d(cin, c, 3, 1, 1), nn.BatchNorm2d(c), nn.ReLU(), nn.MaxPool2d(2, 2)]
            cin = c
        self.features = nn.Sequential(*layers)
        self.fc = nn.Sequential(
            nn.Linear(c * (n_mels // 8), d),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(d, d),
            nn.ReLU(),
        )
        self.n_mels = n_mels
        self.d = d

    def frames(self, x: torch.Tensor) -> torch.Tensor:
        """Per-time-step features (N, T/8, d) before pooling."""
        x = self.features(x)  # (N, C, M, T)
        n, c, m, t = x.shape
        x = x.permute(0, 3, 2, 1).reshape(n, t, m * c)  # BYOL-A's mel-major flatten order
        return self.fc(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.frames(x)
        return x.max(dim=1).values + x.mean(dim=1)


class ByolaAudioEncoder(nn.Module):
    """Our (N, 1, T, F) spectrogram -> AudioNTT2020 -> Linear(d -> out_dim)."""

    def __init__(
        self,
        out_dim: int,
        n_mels: int = 64,
        d: int = 2048,
        channels: int = 64,
        dropout: float = 0.3,
    ) -> None:
        super().__init__()
        self.net = ByolaNTT2020(n_mels=n_mels, d=d, channels=channels, dropout=dropout)
        self.proj = nn.Linear(d, out_dim)
        self.out_dim = out_dim

    def forward(self, spec: torch.Tensor) -> torch.Tensor:
        if spec.shape[-1] != self.net.n_mels:
            raise ValueError(
                f"BYOL-A encoder expects {self.net.n_mels} mel bins (last axis), got "
                f"{tuple(spec.shape)}"
            )
        return self.proj(self.net(spec.transpose(-1, -2)))
