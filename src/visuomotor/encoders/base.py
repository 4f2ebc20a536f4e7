"""The contract every image encoder implements.

``encode(images) -> features [B, D]``: images ``[B, 3, H, W]`` (uint8 0-255 or float 0-1) become ``D``
features normalised to [-1, 1] by per-feature minima and maxima over the training set, which are stored
with the weights (Kase et al. 2019 normalise the CAE features before the LSTM; docs/methods.md A2). Both the
attractor LSTM and the RL learner take any encoder through this contract.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import nn


class ImageShapeError(ValueError):
    """Images whose shape or dtype the encoder cannot take."""


def hwc_to_chw(images: torch.Tensor) -> torch.Tensor:
    """``[B, H, W, 3]`` -> ``[B, 3, H, W]`` (what episode files store -> what encoders take)."""
    return images.permute(0, 3, 1, 2).contiguous()


class ImageEncoder(nn.Module):
    """Base class: preprocessing, feature normalisation, shape reporting. Subclasses define
    ``raw_features(x) -> [B, R]``, ``selected(raw) -> [B, D]`` and ``loss(batch)``."""

    feature_min: torch.Tensor
    feature_max: torch.Tensor
    #: The subclass's configuration dataclass (``CAEConfig``, ``SpatialAEConfig``).
    config: Any

    kind: ClassVar[str] = ""

    def __init__(self, image_size: int, raw_dim: int) -> None:
        super().__init__()
        self.image_size = int(image_size)
        self.register_buffer("feature_min", torch.zeros(raw_dim))
        self.register_buffer("feature_max", torch.ones(raw_dim))

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """Check and convert images to float ``[B, 3, H, W]`` in [0, 1]."""
        if not isinstance(images, torch.Tensor):
            images = torch.as_tensor(images)
        s = self.image_size
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] != s or images.shape[3] != s:
            raise ImageShapeError(
                f"{self.kind} encoder takes images [B, 3, {s}, {s}], got {list(images.shape)}"
                + (
                    "; episode files store [T, H, W, 3]: convert with hwc_to_chw"
                    if images.ndim == 4 and images.shape[-1] == 3
                    else ""
                )
                + (f"; this encoder was trained at {s}x{s}" if images.ndim == 4 and images.shape[1] == 3 else "")
            )
        if images.dtype == torch.uint8:
            return images.float().div_(255.0)
        if not images.is_floating_point():
            raise ImageShapeError(f"images must be uint8 or float, got {images.dtype}")
        return images.float()

    def raw_features(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def selected(self, raw: torch.Tensor) -> torch.Tensor:
        return raw

    @property
    def feature_dim(self) -> int:
        """``D``, the width of :meth:`encode`'s output."""
        return int(self.selected(self.feature_min[None]).shape[1])

    def output_shape(self, batch: int = 1) -> tuple[int, int]:
        return (batch, self.feature_dim)

    def normalise(self, raw: torch.Tensor) -> torch.Tensor:
        lo, hi = self.selected(self.feature_min[None]), self.selected(self.feature_max[None])
        return 2.0 * (self.selected(raw) - lo) / (hi - lo).clamp_min(1e-6) - 1.0

    @torch.no_grad()
    def normalised_features(self, images: torch.Tensor) -> torch.Tensor:
        """Features ``[B, D]`` on the training set's scale, not clamped: an image unlike the training
        frames (or float rounding) can put one slightly outside [-1, 1]."""
        return self.normalise(self.raw_features(self.preprocess(images)))

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Normalised features ``[B, D]`` of images ``[B, 3, H, W]``, within [-1, 1] on any input
        (:meth:`normalised_features` clamped: the LSTM never sees a value outside its training range)."""
        return self.normalised_features(images).clamp_(-1.0, 1.0)

    @torch.no_grad()
    def fit_normalisation(self, raw: torch.Tensor) -> None:
        """Set the per-feature range from raw features ``[N, R]`` of the training set."""
        self.feature_min.copy_(raw.min(0).values)
        self.feature_max.copy_(raw.max(0).values)

    def loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError
