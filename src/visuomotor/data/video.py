"""Annotated camera frames and video files."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from PIL import Image, ImageDraw, ImageFont


def annotate(frame: np.ndarray, lines: Sequence[str], size: int = 256) -> np.ndarray:
    """Upscale ``frame`` [H, W, 3] to ``size`` x ``size`` (nearest) and write ``lines`` on top."""
    img = Image.fromarray(frame).resize((size, size), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=max(10, size // 20))
    y = 2.0
    for line in lines:
        box = draw.textbbox((4, y), line, font=font)
        draw.rectangle((box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1), fill=(0, 0, 0))
        draw.text((4, y), line, fill=(255, 255, 255), font=font)
        y = box[3] + 3
    return np.asarray(img)


def write_video(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 10.0) -> Path:
    """Write ``frames`` to ``path`` (.mp4 via ffmpeg, or .gif), atomically."""
    path = Path(path)
    if not frames:
        raise ValueError("no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if path.suffix.lower() == ".gif":
        imageio.mimwrite(tmp, list(frames), duration=1000.0 / fps, loop=0)
    else:
        imageio.mimwrite(tmp, list(frames), fps=fps, macro_block_size=16)
    os.replace(tmp, path)
    return path
