"""Deep spatial autoencoder (Finn et al. 2016, sec. IV-A; docs/methods.md B1).

Convolutions -> a spatial softmax per channel with a learnable temperature,
``s_cij = exp(a_cij / alpha) / sum_ij exp(a_cij / alpha)``, and its expectation
``f_c = (sum_ij s_cij x_ij, sum_ij s_cij y_ij)``: one 2-D feature point per channel -> one linear layer
decoding a downsampled grayscale image, plus (our addition, ``sprite_kernel > 0``) a learned small
template per point drawn at the point's position. Loss: reconstruction plus the smoothness penalty
``g_slow = ||(f_{t+1} - f_t) - (f_t - f_{t-1})||^2`` on consecutive frames.

Coordinates are in [-1, 1]: x across the image (left to right), y down the image (top to bottom).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

from visuomotor.encoders.base import ImageEncoder


class SpatialSoftmax(nn.Module):
    """Per-channel spatial softmax and its expected (x, y) (Finn et al. 2016, eq. for ``s_cij``, ``f_c``).

    ``[B, C, H, W] -> [B, C, 2]`` points; :meth:`distribution` gives the softmax ``[B, C, H, W]``.
    The temperature ``alpha`` is learnable (kept positive through its logarithm).
    """

    log_temperature: torch.Tensor
    pos_x: torch.Tensor
    pos_y: torch.Tensor
    grid: torch.Tensor

    def __init__(self, height: int, width: int, temperature: float = 1.0, learnable: bool = True) -> None:
        super().__init__()
        if temperature <= 0:
            raise ValueError(f"temperature must be positive, got {temperature}")
        log_t = torch.tensor(math.log(temperature))
        if learnable:
            self.log_temperature = nn.Parameter(log_t)
        else:
            self.register_buffer("log_temperature", log_t)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("pos_x", xs.reshape(-1), persistent=False)
        self.register_buffer("pos_y", ys.reshape(-1), persistent=False)
        # Both coordinates side by side, for the expectation as one product (``[.., hw] x [hw, 2]``).
        self.register_buffer("grid", torch.stack([self.pos_x, self.pos_y], dim=-1), persistent=False)
        self.height, self.width = height, width

    @property
    def temperature(self) -> torch.Tensor:
        return self.log_temperature.exp()

    def distribution(self, features: torch.Tensor) -> torch.Tensor:
        """Softmax maps ``[B, C, h, w]`` of the features divided by the temperature."""
        b, c, h, w = features.shape
        return F.softmax(features.reshape(b, c, h * w) / self.temperature, dim=-1).reshape(b, c, h, w)

    def expectation(self, dist: torch.Tensor) -> torch.Tensor:
        b, c, h, w = dist.shape
        p = dist.reshape(b, c, h * w)
        return torch.stack([p @ self.pos_x, p @ self.pos_y], dim=-1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Points ``[B, C, 2]``: the expectation of each channel's softmax map over the grid."""
        return self.expectation(self.distribution(features))

    def output_shape(self, input_shape: tuple[int, int, int, int]) -> tuple[int, int, int]:
        return (input_shape[0], input_shape[1], 2)


def presence(dist: torch.Tensor, points: torch.Tensor, radius: float = 0.15) -> torch.Tensor:
    """Feature presence ``[B, C]``: softmax mass within ``radius`` (image units of [-1, 1]) of each point.

    A point that tracks one object concentrates its mass near its expectation (presence near 1); a
    channel spread over the image, or split between two places, has low presence. **(design choice:
    the paper text we have does not fix the measure; this one and its radius are ours.)**
    """
    _b, _c, h, w = dist.shape
    ys, xs = torch.meshgrid(
        torch.linspace(-1, 1, h, device=dist.device), torch.linspace(-1, 1, w, device=dist.device), indexing="ij"
    )
    d2 = (xs[None, None] - points[..., 0, None, None]) ** 2 + (ys[None, None] - points[..., 1, None, None]) ** 2
    return (dist * (d2 <= radius * radius)).sum(dim=(-1, -2))


def smoothness_penalty(points: torch.Tensor) -> torch.Tensor:
    """``g_slow`` averaged over windows: points ``[N, T>=3, C, 2]`` of consecutive frames."""
    accel = points[:, 2:] - 2 * points[:, 1:-1] + points[:, :-2]
    return accel.pow(2).sum(dim=(-1, -2)).mean()


@dataclass
class SpatialAEConfig:
    """Convolutions (``channels``, ``kernels``, ``strides``; the last channel count = number of points),
    the decoded grayscale size and the smoothness weight (0 switches it off: ``--no-smoothness``).

    **(design choices, measured on the default dataset; docs/encoders.md)** ``batch_norm`` after each
    convolution (not in the paper) and an initial temperature of 0.1: with unit-scale activations and
    ``alpha = 1`` the softmax maps stay nearly uniform, the expectations become linear image statistics
    and no point tracks the block (best single-point probe 2.1 cm after 734 steps); with ``alpha = 0.1``
    the maps are peaked from the start and several points track the block (0.17 cm after 440 steps).
    """

    image_size: int = 64
    channels: tuple[int, ...] = (32, 32, 16)
    kernels: tuple[int, ...] = (7, 5, 5)
    strides: tuple[int, ...] = (2, 1, 1)
    decoded_size: int = 32
    smoothness: float = 1.0
    temperature: float = 0.1
    presence_radius: float = 0.15
    batch_norm: bool = True
    #: Side (cells of the decoded image) of the template each point draws at its position; 0 = the
    #: paper's linear decoder alone. **(design choice, docs/encoders.md)** A linear map of coordinates
    #: cannot move a blob across the image, so nothing rewarded a point for sitting on the block: on an
    #: Intel Xeon 0-6 of 16 points passed the presence criterion, varying with seed and kernels; with
    #: the templates a point on the block redraws it wherever it is.
    sprite_kernel: int = 7
    #: Width (image units of [-1, 1]) of the Gaussian each point's template is drawn with.
    sprite_sigma: float = 0.1

    def __post_init__(self) -> None:
        self.channels = tuple(int(c) for c in self.channels)
        self.kernels = tuple(int(k) for k in self.kernels)
        self.strides = tuple(int(s) for s in self.strides)
        if not len(self.channels) == len(self.kernels) == len(self.strides):
            raise ValueError("SpatialAEConfig.channels, kernels and strides must have the same length")
        if self.smoothness < 0:
            raise ValueError(f"SpatialAEConfig.smoothness must be >= 0, got {self.smoothness}")
        if not 4 <= self.decoded_size <= self.image_size:
            raise ValueError(f"SpatialAEConfig.decoded_size must lie in [4, image_size], got {self.decoded_size}")
        if self.sprite_kernel < 0 or (self.sprite_kernel and self.sprite_kernel % 2 == 0):
            raise ValueError(f"SpatialAEConfig.sprite_kernel must be 0 or odd, got {self.sprite_kernel}")
        if not 0 < self.sprite_sigma < float("inf"):
            raise ValueError(f"SpatialAEConfig.sprite_sigma must be a positive number, got {self.sprite_sigma}")

    @property
    def points(self) -> int:
        return self.channels[-1]


_NNPACK: bool | None = None
#: A convolution with its batch norm folded in: ``(weight, bias, stride, padding)``.
Folded = tuple[torch.Tensor, torch.Tensor, tuple[int, ...], Any]


def nnpack_ready() -> bool:
    """Whether this PyTorch build's NNPACK is usable (asking also initialises it)."""
    global _NNPACK
    if _NNPACK is None:
        _NNPACK = bool(getattr(torch, "_nnpack_available", lambda: False)())
    return _NNPACK


def _by_nnpack(stride: tuple[int, ...]) -> bool:
    """Stride-1 convolutions go through NNPACK outside autograd: its fast (Winograd / FFT) algorithms
    run the 5x5 layers here ~2x faster than oneDNN at batch 1 and 256 alike, deterministic and equal
    from batch size to batch size (docs/benchmarks.md). The strided first layer stays on oneDNN, which
    is faster for it."""
    return tuple(stride) == (1, 1) and nnpack_ready()


def _layout(weight: torch.Tensor, stride: tuple[int, ...]) -> torch.Tensor:
    """A folded weight in the memory layout its convolution runs fastest with: contiguous (NCHW) for
    NNPACK and for the strided first layer on oneDNN, which then hands NNPACK its input without a copy
    (docs/benchmarks.md); channels-last for a stride-1 layer on oneDNN (the
    fallback without NNPACK)."""
    last = tuple(stride) == (1, 1) and not _by_nnpack(stride)
    return weight.contiguous(memory_format=torch.channels_last if last else torch.contiguous_format)


def _run_folded(x: torch.Tensor, layers: list[Folded]) -> torch.Tensor:
    """``relu(conv(.))`` through folded layers ``(weight, bias, stride, padding)`` (no autograd): stride-1
    layers by NNPACK where available (:func:`_by_nnpack`), the others by oneDNN in the layout of their
    weight (:func:`_layout`)."""
    global _NNPACK
    h = x
    for weight, bias, stride, padding in layers:
        if _by_nnpack(stride):
            try:
                h = torch._nnpack_spatial_convolution(h.contiguous(), weight, bias, padding)
            except RuntimeError as exc:  # NNPACK refused (a platform or shape it lacks): oneDNN from now on
                warnings.warn(f"NNPACK convolution failed ({exc}); using oneDNN", RuntimeWarning, stacklevel=2)
                _NNPACK = False
                h = F.conv2d(h, weight, bias, stride, padding)
        else:
            fmt = torch.contiguous_format if weight.is_contiguous() else torch.channels_last
            h = F.conv2d(h.contiguous(memory_format=fmt), weight, bias, stride, padding)
        h = F.relu(h, inplace=True)
    return h


class SpatialAutoencoder(ImageEncoder):
    """``x [B, 3, H, W] -> points [B, C, 2] -> grayscale [B, S, S]``; features = kept points' (x, y)."""

    kept: torch.Tensor
    decoded_grid: torch.Tensor

    kind = "spatial"

    def __init__(self, config: SpatialAEConfig) -> None:
        super().__init__(config.image_size, 2 * config.points)
        self.config = config
        layers: list[nn.Module] = []
        cin, size = 3, config.image_size
        for cout, k, s in zip(config.channels, config.kernels, config.strides, strict=True):
            layers.append(nn.Conv2d(cin, cout, k, stride=s, padding=k // 2))
            if config.batch_norm:
                layers.append(nn.BatchNorm2d(cout))
            layers.append(nn.ReLU(inplace=True))
            cin, size = cout, (size + 2 * (k // 2) - k) // s + 1
        self.conv = nn.Sequential(*layers)
        self.map_size = size
        self.softmax = SpatialSoftmax(size, size, config.temperature)
        self.decoder = nn.Linear(2 * config.points, config.decoded_size**2)
        self.sprites: nn.Conv2d | None = None
        if config.sprite_kernel > 0:
            k = config.sprite_kernel
            self.sprites = nn.Conv2d(config.points, 1, k, padding=k // 2, bias=False)
            nn.init.zeros_(self.sprites.weight)  # training starts from the paper's decoder
            self.register_buffer("decoded_grid", torch.linspace(-1, 1, config.decoded_size), persistent=False)
        self.register_buffer("kept", torch.ones(config.points))

    def points_and_distribution(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Feature points ``[B, C, 2]`` and softmax maps ``[B, C, h, w]`` of preprocessed images."""
        dist = self.softmax.distribution(self.conv(x))
        return self.softmax.expectation(dist), dist

    def raw_features(self, x: torch.Tensor) -> torch.Tensor:
        """All points flattened ``[B, 2C]`` as ``(x0, y0, x1, y1, ...)``.

        Outside training and autograd (the control loop, feature extraction for the policy) the
        convolutions run through :meth:`_inference_layers`: batch norm folded into each convolution and
        the softmax's temperature into the last, the stride-1 layers by NNPACK and the first by oneDNN
        (:func:`_run_folded`), ~2x faster on a CPU than the modules as trained and equal to them within
        float32 rounding (``tests/test_encoders.py``).
        """
        if self.training or torch.is_grad_enabled():
            return self.points_and_distribution(x)[0].flatten(1)
        return self._inference_points(_run_folded(x, self._inference_layers()))

    @torch.no_grad()
    def normalised_features(self, images: torch.Tensor) -> torch.Tensor:
        """Normalised kept features ``[B, D]`` of images ``[B, 3, H, W]``, not clamped (:meth:`encode`
        clamps them to [-1, 1]).

        In evaluation mode the last convolution and the softmax run for the kept channels only (the
        others' points are never used): the same features as ``normalise(raw_features(x))`` within
        float32 rounding, with a third less work in the control loop (``tests/test_encoders.py``).
        """
        if self.training:
            return super().normalised_features(images)
        *body, last = self._inference_layers()
        weight, bias, lo, scale = self._kept_head(last)
        h = _run_folded(self.preprocess(images), [*body, (weight, bias, last[2], last[3])])
        return self._inference_points(h).sub_(lo).mul_(scale).sub_(1.0)

    def _inference_points(self, h: torch.Tensor) -> torch.Tensor:
        """Points ``[B, 2C]`` of the last layer's maps ``h [B, C, h, w]`` through the folded layers (the
        temperature already divided out): the softmax, and its expectation over the grid as one matrix
        product (``[B, C, hw] x [hw, 2]``; Finn et al. 2016, the feature point ``f_c``)."""
        b, c, height, width = h.shape
        dist = F.softmax(h.reshape(b, c, height * width), dim=-1)
        return torch.matmul(dist, self.softmax.grid).flatten(1)

    def _kept_head(self, last: Folded) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The folded last convolution cut to the kept channels, and the kept features' normalisation
        (``2 (f - lo) / (hi - lo) - 1``), rebuilt when the folded layers, ``kept`` or the range change."""
        key = (self._fold_count, self.kept._version, self.feature_min._version, self.feature_max._version)
        if getattr(self, "_kept_head_key", None) != key:
            idx = torch.nonzero(self.kept > 0.5).flatten()
            lo, hi = self.selected(self.feature_min[None]), self.selected(self.feature_max[None])
            weight = _layout(last[0][idx], last[2])
            self._kept_head_cache = (weight, last[1][idx].contiguous(), lo, 2.0 / (hi - lo).clamp_min(1e-6))
            self._kept_head_key = key
        return self._kept_head_cache

    def _inference_layers(self) -> list[Folded]:
        """The convolutions with batch norm folded in (``w' = w g / sqrt(v + eps)``,
        ``b' = (b - m) g / sqrt(v + eps) + beta``) and, in the last, the softmax's division by its
        temperature ``t`` (``relu(z) / t = relu(z / t)`` as ``t > 0``); rebuilt whenever a weight,
        statistic or the temperature changes."""
        # Read straight from the modules' tensor dicts (Module attribute lookup would cost ~10x more in
        # the control loop); the tensor's identity and storage catch a replaced weight, its version an
        # in-place change.
        if not hasattr(self, "_fold_sources"):
            self._fold_sources = [(d, n) for m in self.conv for d in (m._parameters, m._buffers) for n in d]
            self._fold_sources.append((self.softmax._parameters or self.softmax._buffers, "log_temperature"))
        version = tuple((id(t), t._version, t.data_ptr()) for d, n in self._fold_sources if (t := d[n]) is not None)
        if getattr(self, "_folded_version", None) != version:
            convs = [m for m in self.conv if isinstance(m, nn.Conv2d)]
            norms: list[nn.BatchNorm2d | None] = [m for m in self.conv if isinstance(m, nn.BatchNorm2d)]
            norms = norms or [None] * len(convs)
            layers: list[Folded] = []
            for i, (conv, bn) in enumerate(zip(convs, norms, strict=True)):
                w, b = conv.weight.detach(), cast(torch.Tensor, conv.bias).detach()
                if bn is not None:
                    var, mean = cast(torch.Tensor, bn.running_var), cast(torch.Tensor, bn.running_mean)
                    scale = bn.weight.detach() / torch.sqrt(var + bn.eps)
                    w, b = w * scale[:, None, None, None], (b - mean) * scale + bn.bias.detach()
                if i == len(convs) - 1:
                    k = 1.0 / self.softmax.temperature.detach()
                    w, b = w * k, b * k
                layers.append((_layout(w, conv.stride), b, conv.stride, conv.padding))
            self._folded, self._folded_version = layers, version
            self._fold_count = getattr(self, "_fold_count", 0) + 1
        return self._folded

    def selected(self, raw: torch.Tensor) -> torch.Tensor:
        # The kept columns, recomputed only when ``kept`` changes (it is in the control loop).
        version = self.kept._version
        if getattr(self, "_cols_version", None) != version:
            idx = torch.nonzero(self.kept > 0.5).flatten()
            self._cols = torch.stack([2 * idx, 2 * idx + 1], dim=1).flatten()
            self._cols_version = version
        return raw[:, self._cols]

    @property
    def kept_indices(self) -> list[int]:
        return [int(i) for i in torch.nonzero(self.kept > 0.5).flatten()]

    def target(self, x: torch.Tensor) -> torch.Tensor:
        """Downsampled grayscale reconstruction target ``[B, S, S]`` (ITU-R BT.601 luma)."""
        gray = 0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]
        return F.adaptive_avg_pool2d(gray[:, None], self.config.decoded_size)[:, 0]

    @torch.no_grad()
    def init_decoder_bias(self, images: torch.Tensor) -> None:
        """Start the decoder at the mean target image, so training begins at the mean-image plateau
        instead of spending its first hundred steps learning the background."""
        self.decoder.bias.copy_(self.target(self.preprocess(images)).mean(0).flatten())

    def decode(self, points: torch.Tensor) -> torch.Tensor:
        """Grayscale ``[B, S, S]`` of points ``[B, C, 2]``: the linear decoder (Finn et al. 2016) plus,
        with ``sprite_kernel``, each point's template convolved with a Gaussian at its position."""
        s = self.config.decoded_size
        image = self.decoder(points.flatten(1)).view(-1, s, s)
        if self.sprites is None:
            return image
        g, inv = self.decoded_grid, 0.5 / self.config.sprite_sigma**2
        gx = torch.exp(-((g - points[..., 0:1]) ** 2) * inv)  # [B, C, S], separable in x and y
        gy = torch.exp(-((g - points[..., 1:2]) ** 2) * inv)
        return image + self.sprites(gy[..., :, None] * gx[..., None, :])[:, 0]

    def loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Reconstruction MSE + ``smoothness * g_slow`` over windows of ``batch["window"]`` frames."""
        x = self.preprocess(batch["images"])
        points, _ = self.points_and_distribution(x)
        recon = torch.mean((self.decode(points) - self.target(x)) ** 2)
        window = int(batch.get("window", 1))
        metrics = {"recon": recon.item(), "temperature": self.softmax.temperature.item()}
        total = recon
        if window >= 3 and self.config.smoothness > 0:
            slow = smoothness_penalty(points.view(-1, window, *points.shape[1:]))
            metrics["slow"] = slow.item()
            total = total + self.config.smoothness * slow
        return total, metrics

    @torch.no_grad()
    def presence(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``[B, C, 2]`` and their presence ``[B, C]`` for images ``[B, 3, H, W]``."""
        points, dist = self.points_and_distribution(self.preprocess(images))
        return points, presence(dist, points, self.config.presence_radius)
