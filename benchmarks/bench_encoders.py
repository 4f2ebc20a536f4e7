"""Encoder speed: training images/s through the framework's loop against a bare PyTorch loop of the same
model over tensors already in memory (same run, same batches), and single-image encode latency.

Run: ``.venv/bin/python benchmarks/bench_encoders.py``. Prints a table and writes
``benchmarks/results/encoders.json``. Target: framework overhead under 10%.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from visuomotor.data.frames import load_frames
from visuomotor.encoders import build_encoder
from visuomotor.encoders.train import EncoderTrainConfig, WindowBatches
from visuomotor.runtime.collect import CollectConfig, collect
from visuomotor.training.loop import TrainConfig, fit

RESULTS = Path(__file__).parent / "results"
ROUNDS = 5


def _frames(tmp: Path):
    out = tmp / "bench.h5"
    collect(CollectConfig(out=str(out), demos_per_position=1, recover_share=0.0, max_pushes=2), progress=False)
    return load_frames(out)


def bench(kind: str, frames, steps: int, tmp: Path) -> dict[str, float]:
    cfg = EncoderTrainConfig(data="", out="", model=kind)
    batches = WindowBatches(frames, cfg.batch_windows, seed=0, epoch=1)
    n_batches = min(steps, len(batches))
    batch_list = [batches[i] for i in range(n_batches)]
    images_per_step = batch_list[0]["images"].shape[0]

    # Bare PyTorch: the same model, optimizer and batches, already materialised in memory.
    torch.manual_seed(0)
    model = build_encoder(kind, cfg.model_config())
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    for b in batch_list[:3]:
        loss, _ = model.loss(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    # The framework: fit() with its window batches, validation, metrics, checkpoints and TensorBoard.
    torch.manual_seed(0)
    fw_model = build_encoder(kind, cfg.model_config())

    class Limited:
        def __len__(self) -> int:
            return n_batches

        def __getitem__(self, i: int):
            if i >= n_batches:
                raise IndexError(i)
            return batches[i]

    # Interleave the two (bare pass, framework epoch, ...) so that drift of this shared machine hits both.
    bare_rates, fw_rates = [], []
    for r in range(1, ROUNDS + 1):
        t0 = time.perf_counter()
        for b in batch_list:
            loss, _ = model.loss(b)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)  # as fit() does
            opt.step()
        bare_rates.append(n_batches * images_per_step / (time.perf_counter() - t0))
        result = fit(
            fw_model,
            lambda e: Limited(),
            lambda: [batches[0]],
            TrainConfig(epochs=r, lr=cfg.lr),
            tmp / kind,
            resume=r > 1,
            progress=False,
        )
        # One epoch: its batches, one validation batch, the checkpoint (setup of the call excluded).
        fw_rates.append(n_batches * images_per_step / result["history"][-1]["seconds"])
    bare, framework = statistics.median(bare_rates[1:]), statistics.median(fw_rates[1:])
    model = fw_model

    model.eval()
    one = frames.images[:1]
    lat = []
    with torch.no_grad():
        for _ in range(20):
            model.encode(one)
        for i in range(200):
            t = time.perf_counter()
            model.encode(frames.images[i : i + 1])
            lat.append((time.perf_counter() - t) * 1e3)
    return {
        "model": kind,
        "batch_images": images_per_step,
        "steps": n_batches,
        "bare_images_per_s": bare,
        "framework_images_per_s": framework,
        "overhead": 1.0 - framework / bare,
        "rounds": ROUNDS,
        "encode_ms_median": statistics.median(lat),
        "encode_ms_p95": float(np.percentile(lat, 95)),
    }


def main() -> None:
    torch.set_flush_denormal(True)
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        frames = _frames(tmp)
        rows = [bench(kind, frames, 30, tmp) for kind in ("cae", "spatial")]
    print("| encoder | batch | bare images/s | framework images/s | overhead | encode 1 image median | p95 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['model']} | {r['batch_images']} | {r['bare_images_per_s']:.0f} | {r['framework_images_per_s']:.0f} "
            f"| {r['overhead'] * 100:.1f}% | {r['encode_ms_median']:.2f} ms | {r['encode_ms_p95']:.2f} ms |"
        )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "encoders.json").write_text(json.dumps({"rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
