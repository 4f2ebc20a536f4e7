"""Image encoders: the convolutional autoencoder (Kase et al. 2019) and the deep spatial autoencoder
(Finn et al. 2016), behind one contract (:class:`~visuomotor.encoders.base.ImageEncoder`)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from visuomotor.encoders.base import ImageEncoder, ImageShapeError, hwc_to_chw
from visuomotor.encoders.cae import CAEConfig, ConvAutoencoder
from visuomotor.encoders.spatial import SpatialAEConfig, SpatialAutoencoder, SpatialSoftmax
from visuomotor.training.checkpoint import (
    CheckpointError,
    build_and_load,
    read_checkpoint_config,
    retire_fields,
)

#: Model kinds of ``train-encoder --model``: their config class and module class.
ENCODERS: dict[str, tuple[type, Callable[[Any], ImageEncoder]]] = {
    "cae": (CAEConfig, ConvAutoencoder),
    "spatial": (SpatialAEConfig, SpatialAutoencoder),
}

#: Spatial-encoder options removed after commit f1b886c, with the value a folder written before stores for them.
RETIRED_SPATIAL_FIELDS = {"readout_window": 0, "readout_sharpness": 1.0, "consistency": 0.0}
#: Spatial-encoder options added later, with the value that means what a folder written before did.
INTRODUCED_SPATIAL_FIELDS = {"sprite_kernel": 0}


def build_encoder(kind: str, config: dict[str, Any] | Any) -> ImageEncoder:
    if kind not in ENCODERS:
        raise ValueError(f"unknown encoder {kind!r}; available: {sorted(ENCODERS)}")
    cfg_cls, model_cls = ENCODERS[kind]
    cfg = config if isinstance(config, cfg_cls) else cfg_cls(**config)
    return model_cls(cfg)


def load_encoder(folder: str | Path) -> ImageEncoder:
    """Load an encoder checkpoint folder (``config.json`` + ``model.safetensors``) in eval mode."""
    folder = Path(folder)
    doc = read_checkpoint_config(folder, "encoder")
    kind = doc.get("model")
    if kind not in ENCODERS:
        raise CheckpointError(f"{folder}: unknown encoder model {kind!r}; available: {sorted(ENCODERS)}")
    config = doc["config"]
    if kind == "spatial":
        config = retire_fields(config, RETIRED_SPATIAL_FIELDS, str(folder / "config.json"))
        config = {**INTRODUCED_SPATIAL_FIELDS, **config}
    try:
        with torch.device("meta"):  # the configuration's checks, with nothing allocated
            build_encoder(kind, config)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder}/config.json: bad {kind} configuration ({exc})") from exc
    encoder = build_and_load(lambda: build_encoder(kind, config), folder / "model.safetensors")
    encoder.eval()
    return encoder


def read_keypoints(folder: str | Path) -> dict[str, Any] | None:
    path = Path(folder) / "keypoints.json"
    return json.loads(path.read_text()) if path.is_file() else None


__all__ = [
    "ENCODERS",
    "CAEConfig",
    "ConvAutoencoder",
    "ImageEncoder",
    "ImageShapeError",
    "SpatialAEConfig",
    "SpatialAutoencoder",
    "SpatialSoftmax",
    "build_encoder",
    "hwc_to_chw",
    "load_encoder",
    "read_keypoints",
]
