"""Convolutional autoencoder (Kase et al. 2019, sec. III-B; docs/methods.md A2).

Strided convolutions without pooling (positions matter), a fully connected bottleneck of a few
features, a mirrored transposed-convolution decoder, trained on the mean squared reconstruction error.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from visuomotor.encoders.base import ImageEncoder


@dataclass
class CAEConfig:
    """``channels`` per stride-2 convolution; ``features`` is the bottleneck size."""

    image_size: int = 64
    channels: tuple[int, ...] = (32, 64, 64, 64)
    features: int = 20

    def __post_init__(self) -> None:
        self.channels = tuple(int(c) for c in self.channels)
        if self.image_size % (2 ** len(self.channels)):
            raise ValueError(f"CAEConfig.image_size {self.image_size} must be divisible by 2^{len(self.channels)}")
        if not 2 <= self.features <= 256:
            raise ValueError(f"CAEConfig.features must lie in [2, 256], got {self.features}")


class ConvAutoencoder(ImageEncoder):
    """``x [B, 3, H, W] -> f [B, features] -> x_hat [B, 3, H, W]``."""

    kind = "cae"

    def __init__(self, config: CAEConfig) -> None:
        super().__init__(config.image_size, config.features)
        self.config = config
        chans = (3, *config.channels)
        enc: list[nn.Module] = []
        for cin, cout in itertools.pairwise(chans):
            enc += [nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.ReLU(inplace=True)]
        self.encoder = nn.Sequential(*enc)
        self.grid = config.image_size // 2 ** len(config.channels)
        flat = chans[-1] * self.grid * self.grid
        self.to_features = nn.Linear(flat, config.features)
        self.from_features = nn.Sequential(nn.Linear(config.features, flat), nn.ReLU(inplace=True))
        dec: list[nn.Module] = []
        rev = chans[::-1]
        for i, (cin, cout) in enumerate(itertools.pairwise(rev)):
            dec.append(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1))
            dec.append(nn.ReLU(inplace=True) if i < len(rev) - 2 else nn.Sigmoid())
        self.decoder = nn.Sequential(*dec)

    def raw_features(self, x: torch.Tensor) -> torch.Tensor:
        """Bottleneck ``[B, features]`` of preprocessed images."""
        return self.to_features(self.encoder(x).flatten(1))

    def decode(self, f: torch.Tensor) -> torch.Tensor:
        h = self.from_features(f).view(f.shape[0], -1, self.grid, self.grid)
        return self.decoder(h)

    def loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Mean squared reconstruction error over pixels."""
        x = self.preprocess(batch["images"])
        x_hat = self.decode(self.raw_features(x))
        mse = torch.mean((x_hat - x) ** 2)
        return mse, {"recon": mse.item()}

    @torch.no_grad()
    def reconstruct(self, images: torch.Tensor) -> torch.Tensor:
        """Reconstructions ``[B, 3, H, W]`` in [0, 1]."""
        return self.decode(self.raw_features(self.preprocess(images)))
