"""``visuomotor evaluate-encoder``: how well do an encoder's features locate the block?

A linear probe (least squares with a bias) maps features to the true block position; it is fitted on
``fit_data`` (default: the encoder's own training file) and scored on ``data``, which should hold start
positions the encoder never saw (``collect --positions heldout``). Scores are reported on all frames and
on the frames with the arm at home, where the probe cannot read the block's position off the arm.
``best_point`` is the single kept feature point (spatial encoder) whose own 2-D probe, chosen on the fit
data, locates the block best.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from visuomotor.data.frames import FrameSet, load_frames
from visuomotor.data.video import annotate, write_video
from visuomotor.encoders import load_encoder, read_keypoints
from visuomotor.encoders.spatial import SpatialAutoencoder
from visuomotor.encoders.train import WindowBatches, encode_all
from visuomotor.envs import DEFAULT_ARM, DEFAULT_TASK
from visuomotor.envs.kinematics import inverse_kinematics
from visuomotor.training.checkpoint import file_sha256
from visuomotor.training.loop import evaluate


class LinearProbe:
    """``y = [x, 1] W`` by least squares (a tiny ridge term keeps it well posed)."""

    def __init__(self, ridge: float = 1e-6) -> None:
        self.ridge = ridge

    def fit(self, x: np.ndarray, y: np.ndarray) -> LinearProbe:
        a = np.c_[x, np.ones(len(x))]
        reg = self.ridge * np.eye(a.shape[1])
        reg[-1, -1] = 0.0
        self.w = np.linalg.solve(a.T @ a + reg * len(x), a.T @ y)
        return self

    def predict(self, x: np.ndarray) -> np.ndarray:
        return np.c_[x, np.ones(len(x))] @ self.w


def _errors_cm(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    err = np.linalg.norm(pred - truth, axis=1)[mask] * 100.0
    if err.size == 0:
        return {"mean": float("nan"), "p95": float("nan"), "frames": 0}
    return {"mean": float(err.mean()), "p95": float(np.percentile(err, 95)), "frames": int(err.size)}


def arm_home_mask(frames: FrameSet) -> np.ndarray:
    home = inverse_kinematics(np.asarray(DEFAULT_TASK.home_tip), DEFAULT_ARM)
    return np.max(np.abs(frames.joints - home), axis=1) <= DEFAULT_TASK.home_tol


def _training_file(encoder_dir: str, cfg: dict[str, Any]) -> str:
    """The encoder's training file as recorded, refused unless it is there with the recorded content
    (the path is relative to where ``train-encoder`` ran, so another folder may hold another file)."""
    path = str(cfg.get("data", {}).get("path", ""))
    if not Path(path).is_file():
        raise ValueError(
            f"{encoder_dir}: its training file {path!r} is not here (the path is relative to where "
            "train-encoder ran); pass --fit-data FILE"
        )
    expected = (cfg.get("train") or {}).get("data_sha256")
    if expected is not None and file_sha256(path) != expected:
        raise ValueError(
            f"{encoder_dir}: {path} is not the file the encoder was trained on (its content differs); "
            "pass --fit-data FILE"
        )
    return path


def evaluate_encoder(
    encoder_dir: str, data: str, fit_data: str | None = None, video: str | None = None
) -> dict[str, Any]:
    """The ``evaluate-encoder --json`` document (see the module docstring)."""
    torch.set_flush_denormal(True)
    encoder = load_encoder(encoder_dir)
    cfg = json.loads((Path(encoder_dir) / "config.json").read_text())
    fit_path = fit_data or _training_file(encoder_dir, cfg)
    fit = load_frames(fit_path, image_size=encoder.image_size)
    test = load_frames(data, image_size=encoder.image_size)
    for fs in (fit, test):
        if np.isnan(fs.block_xy).any():
            raise ValueError(f"{fs.source}: no block positions (not a compound-push file)")
    raw_fit_t = encode_all(encoder, fit.images)
    f_fit = encoder.normalise(raw_fit_t).numpy()
    raw_test = encode_all(encoder, test.images)
    f_test = encoder.normalise(raw_test).numpy()
    home_test, all_test = arm_home_mask(test), np.ones(len(test), bool)
    probe = LinearProbe().fit(f_fit, fit.block_xy)
    pred = probe.predict(f_test)
    doc: dict[str, Any] = {
        "encoder": str(encoder_dir),
        "model": encoder.kind,
        "data": str(data),
        "fit_data": str(fit_path),
        "feature_dim": encoder.feature_dim,
        "block_error_cm": {
            "all": _errors_cm(pred, test.block_xy, all_test),
            "arm_home": _errors_cm(pred, test.block_xy, home_test),
        },
        "best_point": None,
        "reconstruction_mse": evaluate(encoder, WindowBatches(test, 21, None, 0))["recon"],
        "kept_points": [],
    }
    if isinstance(encoder, SpatialAutoencoder):
        kept = encoder.kept_indices
        doc["kept_points"] = kept
        best: tuple[float, int, LinearProbe] | None = None
        raw_fit = raw_fit_t.numpy()
        for k in kept:
            p = LinearProbe().fit(raw_fit[:, 2 * k : 2 * k + 2], fit.block_xy)
            e = float(np.linalg.norm(p.predict(raw_fit[:, 2 * k : 2 * k + 2]) - fit.block_xy, axis=1).mean())
            if best is None or e < best[0]:
                best = (e, k, p)
        assert best is not None
        _, k, p = best
        pk = p.predict(raw_test.numpy()[:, 2 * k : 2 * k + 2])
        doc["best_point"] = {
            "index": k,
            "all": _errors_cm(pk, test.block_xy, all_test),
            "arm_home": _errors_cm(pk, test.block_xy, home_test),
        }
        kp = read_keypoints(encoder_dir)
        if kp is not None:
            doc["keypoints"] = [r for r in kp["points"] if r["kept"]]
    if video is not None:
        write_video(video, _overlay_frames(encoder, test))
    return doc


def _overlay_frames(encoder: Any, frames: FrameSet, demo_limit: int = 2, size: int = 256) -> list[np.ndarray]:
    """Frames of the first demos with the kept feature points drawn (spatial) or the probe target."""
    from PIL import Image, ImageDraw

    demos = sorted(set(frames.demo.tolist()))[:demo_limit]
    idx = np.flatnonzero(np.isin(frames.demo, demos))
    out = []
    points = None
    if isinstance(encoder, SpatialAutoencoder):
        with torch.no_grad():
            points, _ = encoder.points_and_distribution(encoder.preprocess(frames.images[torch.from_numpy(idx)]))
    colours = [
        (0, 255, 0),
        (0, 200, 255),
        (255, 200, 0),
        (255, 0, 255),
        (255, 255, 255),
        (0, 0, 0),
        (255, 128, 0),
        (128, 255, 128),
    ]
    for j, i in enumerate(idx):
        frame = annotate(frames.images[i].permute(1, 2, 0).numpy(), [f"demo {frames.demo[i]} t={frames.t[i]}"], size)
        if points is not None:
            img = Image.fromarray(frame)
            draw = ImageDraw.Draw(img)
            for n, k in enumerate(encoder.kept_indices):
                x, y = ((points[j, k].numpy() + 1) / 2 * (size - 1)).tolist()
                c = colours[n % len(colours)]
                draw.ellipse((x - 5, y - 5, x + 5, y + 5), outline=c, width=2)
                draw.text((x + 6, y - 6), str(k), fill=c)
            frame = np.asarray(img)
        out.append(frame)
    return out


def format_encoder_eval(doc: dict[str, Any]) -> str:
    def cell(d: dict[str, float]) -> str:
        return f"mean {d['mean']:.2f} cm, p95 {d['p95']:.2f} cm ({d['frames']} frames)"

    lines = [
        f"{doc['model']} encoder {doc['encoder']} on {doc['data']} (probe fitted on {doc['fit_data']})",
        f"  all features ({doc['feature_dim']}): all frames {cell(doc['block_error_cm']['all'])}",
        f"  {'':>{len(str(doc['feature_dim'])) + 16}}arm home   {cell(doc['block_error_cm']['arm_home'])}",
    ]
    if doc["best_point"]:
        bp = doc["best_point"]
        lines.append(f"  best point #{bp['index']}: all frames {cell(bp['all'])}")
        lines.append(f"  {'':>{len(str(bp['index'])) + 13}}arm home   {cell(bp['arm_home'])}")
        lines.append(f"  kept points {doc['kept_points']}")
    lines.append(f"  reconstruction MSE {doc['reconstruction_mse']:.5f}")
    return "\n".join(lines)
