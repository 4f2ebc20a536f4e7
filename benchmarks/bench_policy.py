"""Attractor-LSTM speed: the control step (encode one 64x64 image + one LSTM step) and training
sequences/s through the framework's loop against a bare PyTorch loop of the same model over the same
tensors in memory, and the same bare loop with two baselines of the training unroll: the model unrolled step
by step through ``nn.LSTMCell``, and the closed loop recorded by autograd op by op (the unroll before its
hand-written backward pass); at the project's default shapes and at the peer-comparison shapes of
DESIGN.md (T=187 steps, 8 joints, 64x64 RGB, batch 5, recurrent size 50).

Run: ``.venv/bin/python benchmarks/bench_policy.py``. Prints a table, writes
``benchmarks/results/policy.json``. Target: control step <= 1 ms median. ``--control-only --json F``
measures the control step alone (the control loop's path against the modules as trained) and writes
``F``: what ``scripts/numerics_matrix.py`` runs under each setting (docs/numerics.md).
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from visuomotor.encoders import build_encoder
from visuomotor.encoders.train import EncoderTrainConfig
from visuomotor.policies.attractor_lstm import AttractorLSTM, AttractorLSTMConfig
from visuomotor.policies.train import SequenceBatches, Sequences
from visuomotor.training.loop import TrainConfig, fit

RESULTS = Path(__file__).parent / "results"
ROUNDS = 5


def _sequences(n: int, t: int, d: int, seed: int = 0) -> Sequences:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, t + 1, d, generator=g) * 2 - 1
    lengths = torch.full((n,), t)
    start = torch.randint(0, 3, (n,), generator=g)
    return Sequences(x, lengths, start, torch.randint(0, 3, (n,), generator=g), ["u"] * n, np.zeros(n, int))


KEPT = 8  # the most points the selection keeps (docs/encoders.md); the quick demo's encoders keep 1-8


def _control_setup(
    hidden: int, joints: int, kernels: tuple[int, ...] | None = None, kept: int = KEPT
) -> tuple[torch.nn.Module, AttractorLSTM]:
    enc_cfg = EncoderTrainConfig(data="", out="").model_config()
    if kernels is not None:  # a lighter encoder candidate (same channels, smaller kernels)
        enc_cfg["kernels"] = kernels
    encoder = build_encoder("spatial", enc_cfg).eval()
    with torch.no_grad():
        encoder.kept.zero_()
        encoder.kept[:kept] = 1.0
    model = AttractorLSTM(AttractorLSTMConfig(feature_dim=encoder.feature_dim, joint_dim=joints, hidden=hidden)).eval()
    return encoder, model


def control_steps(
    variants: dict[str, tuple[int, int, tuple[int, ...] | None, str, int]],
    rounds: int = ROUNDS,
    steps: int = 200,
) -> dict[str, dict[str, float]]:
    """Median and p95 of encode + one LSTM step for each variant ``name: (hidden, joints, kernels, path,
    kept points)``, the variants interleaved round by round so that drift of this shared machine hits
    all of them.

    ``path``: ``"encode"`` is the control loop's (folded batch norm and temperature, NNPACK for the
    stride-1 layers, the last convolution for the kept channels only, ``AttractorLSTM.step``);
    ``"folded"`` computes all 16 points through the folded layers and then picks the kept ones;
    ``"modules"`` runs everything as trained, through the modules (separate batch norm, oneDNN,
    ``nn.LSTMCell`` and ``nn.Linear`` called as modules): the baseline.
    """
    setups = {name: _control_setup(h, j, k, n) for name, (h, j, k, _, n) in variants.items()}
    image = torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8)
    lat: dict[str, list[float]] = {name: [] for name in variants}
    with torch.no_grad():
        for r in range(rounds + 1):
            for name, (_, joints, _, path, _) in variants.items():
                encoder, model = setups[name]
                j = torch.zeros(1, joints)
                hc = model.initial_state(torch.tensor([0]))
                for _ in range(steps):
                    t0 = time.perf_counter()
                    if path == "encode":
                        f = encoder.encode(image)
                    elif path == "folded":
                        f = encoder.normalise(encoder.raw_features(encoder.preprocess(image)))
                    else:
                        x = encoder.preprocess(image)
                        f = encoder.normalise(encoder.points_and_distribution(x)[0].flatten(1))
                    x = torch.cat([f, model.normalise_joints(j)], dim=1)
                    if path == "modules":
                        hc = model.cell(x, hc)
                        _ = x + model.head(hc[0])
                    else:
                        _, hc = model.step(x, hc)
                    if r > 0:  # round 0 warms up
                        lat[name].append((time.perf_counter() - t0) * 1e3)
    return {name: {"median_ms": statistics.median(v), "p95_ms": float(np.percentile(v, 95))} for name, v in lat.items()}


class _StepByStep(AttractorLSTM):
    """The same model unrolled step by step through ``nn.LSTMCell`` (the general blend path): the
    first baseline of the training unroll."""

    _rollout_open_features = AttractorLSTM._rollout_blend


class _RecordedLoop(AttractorLSTM):
    """The training unroll before the hand-written backward pass (docs/policy.md, v17 Finding 1): the
    features' share of the gates for all steps at once as now, the closed loop recorded by autograd op
    by op. The second baseline."""

    def _rollout_open_features(
        self, x: torch.Tensor, hc: tuple[torch.Tensor, torch.Tensor], joint_noise: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        t = x.shape[1]
        f = self.config.feature_dim
        w_ih, w_hh = self.cell.weight_ih, self.cell.weight_hh
        w_head, b_head = self.head.weight, self.head.bias
        gates_f = (torch.matmul(x[..., :f], w_ih[:, :f].T) + self.cell.bias_ih + self.cell.bias_hh).unbind(1)
        w_j, w_hh_t, w_hj, b_hj = w_ih[:, f:].T, w_hh.T, w_head[f:].T, b_head[f:]
        (h, c), j = hc, x[:, 0, f:]
        hs, cs, joints = [], [], []
        for k in range(t):
            if k > 0 and joint_noise is not None:
                j = j + joint_noise[:, k]
            gi, gf, gg, go = torch.addmm(torch.addmm(gates_f[k], j, w_j), h, w_hh_t).chunk(4, 1)
            c = torch.addcmul(gf.sigmoid() * c, gi.sigmoid(), gg.tanh())
            h = go.sigmoid() * c.tanh()
            j = j + torch.addmm(b_hj, h, w_hj)
            hs.append(h)
            cs.append(c)
            joints.append(j)
        hh = torch.stack(hs, 1)
        pred_f = x[..., :f] + torch.matmul(hh, w_head[:f].T) + b_head[:f]
        return torch.cat([pred_f, torch.stack(joints, 1)], dim=-1), torch.cat([hh, torch.stack(cs, 1)], dim=-1)


def _bare_pass(model: AttractorLSTM, opt: torch.optim.Optimizer, mats: list[dict[str, torch.Tensor]]) -> float:
    """Seconds for one bare pass of Adam steps over the batches, clipping gradients as ``fit`` does."""
    t0 = time.perf_counter()
    for b in mats:
        loss, _ = model.loss(b)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    return time.perf_counter() - t0


def training(hidden: int, joints: int, t: int, batch: int, n: int, tmp: Path, name: str) -> dict[str, float]:
    d = 2 + joints
    seqs = _sequences(n, t, d)
    cfg = AttractorLSTMConfig(feature_dim=2, joint_dim=joints, hidden=hidden)
    batches = SequenceBatches(seqs, batch, seed=0, epoch=1)
    mats = [batches[i] for i in range(len(batches))]

    torch.manual_seed(0)
    model = AttractorLSTM(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    torch.manual_seed(0)
    step_model = _StepByStep(cfg)
    step_opt = torch.optim.Adam(step_model.parameters(), lr=3e-3)
    torch.manual_seed(0)
    rec_model = _RecordedLoop(cfg)
    rec_opt = torch.optim.Adam(rec_model.parameters(), lr=3e-3)
    torch.manual_seed(0)
    fw_model = AttractorLSTM(cfg)
    # Interleave the four (bare pass, step-by-step pass, recorded-loop pass, framework epoch, ...) so
    # that drift of this shared machine hits all of them.
    bare_rates, step_rates, rec_rates, fw_rates = [], [], [], []
    for r in range(1, ROUNDS + 1):
        bare_rates.append(n / _bare_pass(model, opt, mats))
        step_rates.append(n / _bare_pass(step_model, step_opt, mats))
        rec_rates.append(n / _bare_pass(rec_model, rec_opt, mats))
        result = fit(
            fw_model,
            lambda e: SequenceBatches(seqs, batch, 0, e),
            lambda: [mats[0]],
            TrainConfig(epochs=r, lr=3e-3),
            tmp / name,
            resume=r > 1,
            progress=False,
        )
        fw_rates.append(n / result["history"][-1]["seconds"])  # one epoch, setup of the call excluded
    bare, epoch = statistics.median(bare_rates[1:]), statistics.median(fw_rates[1:])
    return {
        "bare_sequences_per_s": bare,
        "step_by_step_sequences_per_s": statistics.median(step_rates[1:]),
        "recorded_loop_sequences_per_s": statistics.median(rec_rates[1:]),
        "framework_sequences_per_s": epoch,
        "overhead": 1 - epoch / bare,
        "rounds": ROUNDS,
    }


def control_only(path: str) -> None:
    """The control step at the default shapes against the modules as trained, written to ``path``."""
    control = control_steps({"default": (64, 5, None, "encode", KEPT), "modules": (64, 5, None, "modules", KEPT)})
    control["ratio"] = control["default"]["median_ms"] / control["modules"]["median_ms"]
    control["threads"] = torch.get_num_threads()
    control["capability"] = torch.backends.cpu.get_cpu_capability()
    print(json.dumps(control))
    Path(path).write_text(json.dumps(control, indent=2) + "\n")


def main() -> None:
    import argparse

    p = argparse.ArgumentParser(description="attractor-LSTM speed (docs/benchmarks.md, docs/numerics.md)")
    p.add_argument("--control-only", action="store_true", help="measure the control step alone")
    p.add_argument("--json", default="control.json", help="with --control-only: where to write it")
    args = p.parse_args()
    torch.set_flush_denormal(True)
    if args.control_only:
        control_only(args.json)
        return
    # The control loop's path at both shapes, beside the folded all-points path, the modules as trained
    # (the baseline) and a lighter candidate (3x3 kernels; its
    # encoder quality is not measured).
    control = control_steps(
        {
            "default": (64, 5, None, "encode", KEPT),
            "peer": (50, 8, None, "encode", KEPT),
            "default_all_points_folded": (64, 5, None, "folded", KEPT),
            "default_modules_as_trained": (64, 5, None, "modules", KEPT),
            "default_2_points": (64, 5, None, "encode", 2),
            "kernels_7_3_3": (64, 5, (7, 3, 3), "encode", KEPT),
        }
    )
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for name, hidden, joints, t, batch, n in (("default", 64, 5, 130, 8, 240), ("peer", 50, 8, 187, 5, 100)):
            row = {"shapes": name, "hidden": hidden, "joints": joints, "T": t, "batch": batch}
            row.update({f"control_{k}": v for k, v in control[name].items()})
            row.update(training(hidden, joints, t, batch, n, tmp, name))
            rows.append(row)
    print(
        "| shapes | hidden | joints | T | batch | control step median | p95 | bare seq/s | framework seq/s | overhead "
        "| step-by-step unroll seq/s | speed-up | recorded loop seq/s | speed-up |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['shapes']} | {r['hidden']} | {r['joints']} | {r['T']} | {r['batch']} "
            f"| {r['control_median_ms']:.3f} ms "
            f"| {r['control_p95_ms']:.3f} ms | {r['bare_sequences_per_s']:.0f} | {r['framework_sequences_per_s']:.0f} "
            f"| {r['overhead'] * 100:.1f}% | {r['step_by_step_sequences_per_s']:.0f} "
            f"| {r['bare_sequences_per_s'] / r['step_by_step_sequences_per_s']:.2f} x "
            f"| {r['recorded_loop_sequences_per_s']:.0f} "
            f"| {r['bare_sequences_per_s'] / r['recorded_loop_sequences_per_s']:.2f} x |"
        )
    base = control["default_modules_as_trained"]["median_ms"]
    for name, r in control.items():
        print(
            f"control step, {name}: {r['median_ms']:.3f} ms median, {r['p95_ms']:.3f} ms p95, "
            f"{r['median_ms'] / base:.2f} x the modules as trained"
        )
    RESULTS.mkdir(exist_ok=True)
    out = {"rows": rows, "control_step": control, "kept_points": KEPT, "threads": torch.get_num_threads()}
    (RESULTS / "policy.json").write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
