"""``visuomotor train-encoder``: train an image encoder on the frames of an episode file.

Batches are windows of 3 consecutive frames of one demonstration (the smoothness penalty needs them;
the CAE ignores the grouping). Each epoch tiles every training demo into windows from an offset that
rotates with the epoch, so every frame is seen once per epoch; the order depends only on
``(seed, epoch)``, which makes ``--resume`` end with the same weights as an uninterrupted run.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import torch

from visuomotor.data.episodes import EpisodeDataset
from visuomotor.data.frames import FrameSet, load_frames
from visuomotor.encoders import ENCODERS, build_encoder
from visuomotor.encoders.base import ImageEncoder
from visuomotor.encoders.cae import ConvAutoencoder
from visuomotor.encoders.keypoints import SelectionConfig, select_points
from visuomotor.encoders.spatial import SpatialAEConfig, SpatialAutoencoder
from visuomotor.training.checkpoint import file_sha256, save_checkpoint
from visuomotor.training.loop import TrainConfig, candidate_seed, fit

WINDOW = 3


@dataclass
class EncoderTrainConfig:
    """Everything ``train-encoder`` needs; saved as the run's ``config.json``."""

    #: The episode file (.h5) whose images it trains on.
    data: str
    #: The checkpoint and run folder.
    out: str
    #: ``spatial``: the deep spatial autoencoder (Finn et al. 2016); ``cae``: the convolutional
    #: autoencoder of Kase et al. 2019.
    model: Literal["cae", "spatial"] = "spatial"
    #: Passes over the training images.
    epochs: int = 10
    #: Images are resized to this many pixels square.
    image_size: int = 64
    #: The seed of the weights, the split and the batches.
    seed: int = 0
    #: Spatial: the smoothness penalty g_slow on the feature points' acceleration (docs/methods.md B1);
    #: ``--no-smoothness`` drops it.
    smoothness: bool = True
    #: The smoothness penalty's weight against the reconstruction loss.
    smoothness_weight: float = 1.0
    #: Windows of three consecutive frames per batch (the smoothness term needs three).
    batch_windows: int = 21
    #: Adam's learning rate.
    lr: float = 3e-3
    #: Share of the demos (whole demos) held out for validation.
    val_share: float = 0.1
    #: CAE: the bottleneck size.
    features: int = 20
    #: Spatial: feature points (the last convolution's channels).
    points: int = 16
    #: Feature-point selection (:class:`~visuomotor.encoders.keypoints.SelectionConfig`): least presence.
    min_presence: float = 0.5
    #: Colour augmentation of the training batches: each window's frames get one random offset per
    #: colour channel, uniform in +-``colour_jitter`` of the full range (0 switches it off). **(design
    #: choice, docs/encoders.md)** 0.1: the spatial encoder then keeps more points that track the block,
    #: locates it 10x better on held-out positions and as well with the distractor condition's changed
    #: table colour and extra object.
    colour_jitter: float = 0.1
    #: Replace a finished checkpoint already in ``out`` (otherwise refused, so nothing is lost by accident).
    overwrite: bool = False
    #: Train on the file's first ``max_demos`` demos only (0 = all of them).
    max_demos: int = 0
    #: Spatial encoder: each point also draws a learned template at its position (``SpatialAEConfig.
    #: sprite_kernel``); off (``--linear-decoder``) = the paper's linear decoder alone.
    sprites: bool = True
    #: Spatial encoder: train this many encoders (seeds ``seed + 1000 k``) for ``candidate_epochs`` each
    #: and continue the one whose kept points score highest (:func:`candidate_score`, from the points
    #: alone: no block position) to ``epochs``; 1: one encoder from ``seed``. The candidates stay in
    #: ``OUT.candidates/``.
    candidates: int = 1
    #: Epochs of each candidate before the choice.
    candidate_epochs: int = 2

    def __post_init__(self) -> None:
        if self.model not in ENCODERS:
            raise ValueError(f"EncoderTrainConfig.model must be one of {sorted(ENCODERS)}, got {self.model!r}")
        if not 0.0 <= self.val_share < 0.5:
            raise ValueError(f"EncoderTrainConfig.val_share must lie in [0, 0.5), got {self.val_share}")
        if self.batch_windows < 1:
            raise ValueError(f"EncoderTrainConfig.batch_windows must be >= 1, got {self.batch_windows}")
        if not 0.0 <= self.colour_jitter < 1.0:
            raise ValueError(f"EncoderTrainConfig.colour_jitter must lie in [0, 1), got {self.colour_jitter}")
        if self.points < 1 or self.features < 1:
            raise ValueError(f"EncoderTrainConfig.points and features must be >= 1, got {self.points}, {self.features}")
        if self.candidates < 1 or self.candidate_epochs < 1:
            raise ValueError(
                "EncoderTrainConfig.candidates and candidate_epochs must be >= 1, got "
                f"{self.candidates} and {self.candidate_epochs}"
            )
        if self.max_demos < 0:
            raise ValueError(f"EncoderTrainConfig.max_demos must be >= 0 (0 = all), got {self.max_demos}")
        TrainConfig(epochs=self.epochs, lr=self.lr, seed=self.seed)  # validates those fields
        if self.model == "spatial":
            SpatialAEConfig(**self.model_config())  # and the spatial model's

    def model_config(self) -> dict[str, Any]:
        if self.model == "cae":
            return {"image_size": self.image_size, "features": self.features}
        weight = self.smoothness_weight if self.smoothness else 0.0
        return {
            "image_size": self.image_size,
            "channels": (32, 32, self.points),
            "smoothness": weight,
            **({} if self.sprites else {"sprite_kernel": 0}),
        }


class WindowBatches:
    """The batches of one epoch: ``{"images": uint8 [B*3, 3, H, W], "window": 3}``.

    ``jitter > 0`` (training batches only): every window's frames are shifted by one random offset per
    colour channel, uniform in ``+-jitter * 255`` and clipped, drawn from ``(seed, epoch, batch)`` so a
    resumed run sees the same batches. A changed table colour or light then moves no feature point.
    """

    def __init__(
        self,
        frames: FrameSet,
        batch_windows: int,
        seed: int | None,
        epoch: int,
        jitter: float = 0.0,
    ) -> None:
        windows = frames.windows(WINDOW, offset=epoch % WINDOW if seed is not None else 0)
        if seed is not None:
            windows = windows[np.random.default_rng([seed, epoch]).permutation(len(windows))]
        self.frames, self.windows, self.bw = frames, windows, batch_windows
        self.seed, self.epoch, self.jitter = seed, epoch, jitter if seed is not None else 0.0

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return (self[i] for i in range(len(self)))

    def __len__(self) -> int:
        return math.ceil(len(self.windows) / self.bw)

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not 0 <= i < len(self):
            raise IndexError(i)
        idx = self.windows[i * self.bw : (i + 1) * self.bw].reshape(-1)
        images = self.frames.images[torch.from_numpy(idx)]
        if self.jitter > 0:
            images = self._offset_windows(images, i, self.jitter, stream=7)
        return {"images": images, "window": WINDOW}

    def _offset_windows(self, images: torch.Tensor, batch: int, amount: float, stream: int) -> torch.Tensor:
        """``images`` with one random offset per window and colour channel, uniform in ``+-amount * 255``
        (drawn from ``(seed, epoch, batch, stream)``), then rounded and clipped to uint8."""
        rng = np.random.default_rng([int(self.seed or 0), self.epoch, batch, stream])  # seeded batches only
        offset = rng.uniform(-amount, amount, (len(images) // WINDOW, 1, 3, 1, 1)) * 255.0
        x = images.view(-1, WINDOW, *images.shape[1:]).to(torch.float32)
        moved = x + torch.from_numpy(offset).float()
        return moved.round_().clamp_(0, 255).to(torch.uint8).view_as(images)


def split_demos(n: int, val_share: float, seed: int) -> tuple[list[int], list[int]]:
    """Hold out ``ceil(val_share * n)`` whole demos (at least one when there are two or more)."""
    order = np.random.default_rng([seed, 12345]).permutation(n)
    n_val = min(n - 1, max(1 if n >= 2 and val_share > 0 else 0, math.ceil(val_share * n)))
    return sorted(int(i) for i in order[n_val:]), sorted(int(i) for i in order[:n_val])


@torch.no_grad()
def encode_all(encoder: ImageEncoder, images: torch.Tensor, batch: int = 256) -> torch.Tensor:
    """Raw features ``[N, R]`` of uint8 images ``[N, 3, H, W]``."""
    encoder.eval()
    return torch.cat(
        [encoder.raw_features(encoder.preprocess(images[i : i + batch])) for i in range(0, len(images), batch)]
    )


@torch.no_grad()
def points_and_presence(
    encoder: SpatialAutoencoder, images: torch.Tensor, batch: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    pts, pres = [], []
    for i in range(0, len(images), batch):
        p, q = encoder.presence(images[i : i + batch])
        pts.append(p.numpy())
        pres.append(q.numpy())
    return np.concatenate(pts), np.concatenate(pres)


def candidate_score(keypoints: dict[str, Any]) -> float:
    """How sharply an encoder's kept points follow something that moves, from its ``keypoints.json``
    alone (no object position): the largest ``presence x position std`` over its kept points. A point
    locked on the block or the object is both concentrated (presence near 1) and spread over the frames
    (std 0.15-0.25 of the half image); points on an arm are diffuse or follow it less sharply, points on
    the table or the goal are static (docs/experiments/rl-history.md, docs/numerics.md). 0 when no point
    is kept."""
    rows = [r for r in keypoints["points"] if r["kept"]]
    return max((r["presence_mean"] * r["position_std"] for r in rows), default=0.0)


def train_candidates(
    config: EncoderTrainConfig, root: Path, doc_path: Path, progress: bool = True
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Train ``config.candidates`` encoders of ``config`` (candidate ``k``: seed ``config.seed + 1000 k``,
    in ``root/k``) for ``config.candidate_epochs`` each, continue the best-scored one (:func:`candidate_score`) to
    ``config.epochs`` in its folder (the same weights as that seed's straight run) and copy it to
    ``config.out``. The scores go to ``doc_path`` as each is known, so a killed run picks up where it
    was. Returns that document, ``{"candidates": [{"index", "seed", "epochs", "score"}], "chosen"}``, and
    the chosen encoder's :func:`train_encoder` result."""
    from visuomotor.training.checkpoint import atomic_write_json, replace_folder_with_copy

    def train(out: Path, seed: int, epochs: int) -> dict[str, Any]:
        one = replace(config, out=str(out), seed=seed, epochs=epochs, candidates=1, overwrite=False)
        return train_encoder(one, resume=True, progress=progress)  # resume: what a killed run left half done

    short = min(config.candidate_epochs, config.epochs)
    doc: dict[str, Any] = json.loads(doc_path.read_text()) if doc_path.is_file() else {"candidates": []}
    for k in range(len(doc["candidates"]), config.candidates):
        seed = candidate_seed(config.seed, k)
        train(root / str(k), seed, short)
        score = candidate_score(json.loads((root / str(k) / "keypoints.json").read_text()))
        doc["candidates"].append({"index": k, "seed": seed, "epochs": short, "score": score})
        atomic_write_json(doc_path, doc)
    chosen = max(doc["candidates"], key=lambda c: (c["score"], -c["index"]))
    doc["chosen"] = chosen["index"]
    atomic_write_json(doc_path, doc)
    src = root / str(chosen["index"])
    result = train(src, chosen["seed"], config.epochs)
    replace_folder_with_copy(src, config.out)
    return doc, {**result, "out": str(Path(config.out))}


def check_trainable_frames(frames: FrameSet, path: str) -> None:
    """A ``ValueError`` naming ``path`` for training frames an encoder cannot learn from: no window of
    :data:`WINDOW` consecutive frames of one demo (every demo too short), or one image repeated (all
    black: a camera that was not on)."""
    if not len(frames.windows(WINDOW)):
        raise ValueError(
            f"{path}: every training demo is shorter than {WINDOW} frames; train-encoder learns from windows of "
            f"{WINDOW} consecutive frames"
        )
    if bool((frames.images == frames.images[:1]).all()):
        level = int(frames.images.flatten()[0])
        raise ValueError(
            f"{path}: every training image is the same (each pixel {level}): no camera signal to learn from "
            "(was the camera on?)"
        )


def train_encoder(config: EncoderTrainConfig, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Train, select feature points (spatial), fit the normalisation and save the checkpoint folder.
    With ``config.candidates`` > 1 (spatial), the best of that many candidates (:func:`train_candidates`,
    in ``OUT.candidates/``, always resumable)."""
    if config.candidates > 1 and config.model == "spatial":
        out = Path(config.out)
        if (out / "model.safetensors").is_file() and not config.overwrite and not resume:
            raise FileExistsError(
                f"{out} holds a finished checkpoint; choose another --out, or pass --overwrite to replace it"
            )
        root = out.with_name(out.name + ".candidates")
        if config.overwrite and not resume:
            shutil.rmtree(root, ignore_errors=True)
        root.mkdir(parents=True, exist_ok=True)
        doc, result = train_candidates(config, root, root / "candidates.json", progress)
        return {**result, "candidates": doc}
    torch.set_flush_denormal(True)  # low-temperature softmaxes make denormals, which CPUs handle slowly
    out = Path(config.out)
    with EpisodeDataset(config.data) as ds:
        n_demos = min(len(ds), config.max_demos) if config.max_demos else len(ds)
    train_ids, val_ids = split_demos(n_demos, config.val_share, config.seed)
    train = load_frames(config.data, train_ids, config.image_size)
    val = load_frames(config.data, val_ids, config.image_size) if val_ids else None
    check_trainable_frames(train, config.data)
    if val is not None and not len(val.windows(WINDOW)):  # validation demos too short to score: none
        val = None
    torch.manual_seed(config.seed)
    encoder = build_encoder(config.model, config.model_config())
    if isinstance(encoder, SpatialAutoencoder):
        encoder.init_decoder_bias(train.images[:: max(1, len(train) // 512)])
    run_config = {**asdict(config), "data_sha256": file_sha256(config.data)}  # resume: the same data
    t0 = time.perf_counter()
    result = fit(
        encoder,
        train_batches=lambda epoch: WindowBatches(
            train,
            config.batch_windows,
            config.seed,
            epoch,
            config.colour_jitter,
        ),
        val_batches=lambda: WindowBatches(val if val is not None else train, config.batch_windows, None, 0),
        config=TrainConfig(epochs=config.epochs, lr=config.lr, seed=config.seed),
        run_dir=out,
        resume=resume,
        overwrite=config.overwrite,
        progress=progress,
        desc=f"train-encoder {config.model}",
        run_config=run_config,
    )
    seconds = time.perf_counter() - t0
    keypoints = None
    if isinstance(encoder, SpatialAutoencoder):
        pts, pres = points_and_presence(encoder, train.images)
        keypoints = select_points(pts, pres, train.windows(WINDOW), SelectionConfig(min_presence=config.min_presence))
        encoder.kept.zero_()
        encoder.kept[keypoints["kept"]] = 1.0
    encoder.fit_normalisation(encode_all(encoder, train.images))
    extra = {
        "train": run_config,
        "data": {
            "path": str(Path(config.data)),
            "train_demos": train_ids,
            "val_demos": val_ids,
            "train_frames": len(train),
            "val_frames": len(val) if val is not None else 0,
        },
        "best_epoch": result["best_epoch"],
        "best_val_loss": result["best_val"],
        "validated": val is not None,
        "train_seconds": seconds,
        "feature_dim": encoder.feature_dim,
    }
    files = {"keypoints.json": (json.dumps(keypoints, indent=2) + "\n").encode()} if keypoints is not None else {}
    save_checkpoint(out, "encoder", config.model, asdict(encoder.config), encoder.state_dict(), extra, files)
    _plots(out, encoder, result["history"], val if val is not None else train)
    return {
        "out": str(out),
        "seconds": seconds,
        **{k: extra[k] for k in ("best_epoch", "best_val_loss", "validated", "feature_dim")},
        "kept_points": keypoints["kept"] if keypoints else [],
    }


def _plots(out: Path, encoder: ImageEncoder, history: list[dict[str, Any]], frames: FrameSet) -> None:
    """``loss_curves.png`` and ``reconstructions.png`` (inputs above, decodings below)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    epochs = [h["epoch"] for h in history]
    for key in ("train/loss", "val/loss", "train/recon", "val/recon"):
        if history and key in history[0]:
            ax.plot(epochs, [h[key] for h in history], label=key, ls="-" if "loss" in key else "--")
    ax.set_xlabel("epoch")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.set_title(f"{encoder.kind} encoder")
    fig.tight_layout()
    fig.savefig(out / "loss_curves.png", dpi=100)
    plt.close(fig)

    idx = torch.linspace(0, len(frames) - 1, 8).long()
    images = frames.images[idx]
    with torch.no_grad():
        x = encoder.preprocess(images)
        if isinstance(encoder, SpatialAutoencoder):
            points, _ = encoder.points_and_distribution(x)
            decoded = encoder.decode(points).clamp(0, 1)
            target = encoder.target(x)
            rows = [target.numpy(), decoded.numpy()]
            kept = encoder.kept_indices
        else:
            decoded = cast(ConvAutoencoder, encoder).reconstruct(images)
            rows = [x.permute(0, 2, 3, 1).numpy(), decoded.permute(0, 2, 3, 1).numpy()]
            points, kept = None, []
    fig, axes = plt.subplots(2, 8, figsize=(12, 3.2))
    for r, row in enumerate(rows):
        for c in range(8):
            a = axes[r, c]
            a.imshow(row[c], cmap="gray" if row[c].ndim == 2 else None, vmin=0, vmax=1)
            a.axis("off")
            if r == 0 and points is not None:
                s = row[c].shape[0]
                for k in kept:
                    px, py = points[c, k].numpy()
                    a.plot((px + 1) / 2 * (s - 1), (py + 1) / 2 * (s - 1), "o", ms=3, mfc="none", mec="lime")
    axes[0, 0].set_title("input" + (" + kept points" if kept else ""), fontsize=8, loc="left")
    axes[1, 0].set_title("reconstruction", fontsize=8, loc="left")
    fig.tight_layout()
    fig.savefig(out / "reconstructions.png", dpi=100)
    plt.close(fig)
