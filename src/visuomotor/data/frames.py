"""Frames of an episode file in memory, for image encoders: images, joints, block positions, windows."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from visuomotor.data.episodes import DatasetError, EpisodeDataset
from visuomotor.envs import ENV_ID


@dataclass
class FrameSet:
    """All frames of some demos. ``images`` uint8 ``[N, 3, H, W]``; ``demo``/``t`` index each frame."""

    images: torch.Tensor
    joints: np.ndarray
    block_xy: np.ndarray
    demo: np.ndarray
    t: np.ndarray
    source: str

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def windows(self, length: int = 3, offset: int = 0) -> np.ndarray:
        """Non-overlapping windows ``[M, length]`` of consecutive frames of one demo, tiled from ``offset``."""
        out = []
        starts = np.flatnonzero(np.r_[True, self.demo[1:] != self.demo[:-1]])
        ends = np.r_[starts[1:], len(self.demo)]
        for s, e in zip(starts, ends, strict=True):
            first = s + (offset % length)
            for a in range(first, e - length + 1, length):
                out.append(np.arange(a, a + length))
        return np.array(out, dtype=np.int64).reshape(-1, length)

    def subset(self, mask: np.ndarray) -> FrameSet:
        idx = np.flatnonzero(mask)
        return FrameSet(
            self.images[torch.from_numpy(idx)],
            self.joints[idx],
            self.block_xy[idx],
            self.demo[idx],
            self.t[idx],
            self.source,
        )


def _block_xy(states: np.ndarray) -> np.ndarray:
    """Block (x, y) from ``mjSTATE_FULLPHYSICS`` rows: time first, then qpos (the block's free joint first)."""
    offset = 1  # mjSTATE_TIME is one number and comes first in the state layout
    return states[:, offset : offset + 2].copy()


def load_frames(path: str | os.PathLike, demos: list[int] | None = None, image_size: int | None = None) -> FrameSet:
    """Load the frames of ``demos`` (default all) of an episode file; check the image size."""
    images, joints, block, demo_idx, t_idx = [], [], [], [], []
    with EpisodeDataset(path) as ds:
        if len(ds) == 0:
            raise DatasetError(path, "holds no demos; record some with `visuomotor collect`")
        for i in demos if demos is not None else range(len(ds)):
            ep = ds.load(i)
            if image_size is not None and ep.images.shape[1:3] != (image_size, image_size):
                raise DatasetError(
                    path,
                    f"images are {ep.images.shape[1]}x{ep.images.shape[2]}, expected "
                    f"{image_size}x{image_size} (--image-size)",
                    ds.keys[i],
                )
            images.append(torch.from_numpy(ep.images).permute(0, 3, 1, 2).contiguous())
            joints.append(ep.joints)
            # The block's position is known for the built-in task only (NaN elsewhere).
            block.append(_block_xy(ep.states) if ds.env_id == ENV_ID else np.full((ep.num_samples, 2), np.nan))
            demo_idx.append(np.full(ep.num_samples, i))
            t_idx.append(np.arange(ep.num_samples))
    return FrameSet(
        torch.cat(images),
        np.concatenate(joints),
        np.concatenate(block),
        np.concatenate(demo_idx),
        np.concatenate(t_idx),
        str(path),
    )
