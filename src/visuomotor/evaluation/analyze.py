"""``visuomotor analyze``: where do the units' hidden-state trajectories meet? (Kase et al. 2019, sec. IV-D)

Principal components of the LSTM's hidden and cell states over every unit sequence of a dataset,
coloured by unit, with the learned initial states (attractors) marked; and the mean distance
``||H_p(T_p) - H_q(0)||`` over the pairs ``(p, q)`` in the constraint set E versus pairs not in E. A
model with attractors has the first much smaller than the second.

It also probes for *causal confusion* (docs/policy.md): every unit is generated closed loop on the
joints twice, once with its measured image features and once with the features frozen at the unit's
first step (a world that does not react). ``feature_freeze`` gives, per unit, the joint path length of
the demonstration and of both generations; a ratio ``frozen / measured`` near 0 means the network moves
only when the image moves — it follows the block instead of pushing it, and in closed loop it stalls.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from visuomotor.policies.runner import load_policy_folder
from visuomotor.policies.train import build_sequences, load_demos
from visuomotor.training.checkpoint import atomic_write_json


def pca(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, the first ``k`` principal axes ``[k, D]`` and their explained-variance ratios."""
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    var = s**2 / max(1, len(x) - 1)
    return mean, vt[:k], var[:k] / var.sum()


@torch.no_grad()
def feature_freeze(
    model: Any, names: list[str], batch: dict[str, torch.Tensor], pred: torch.Tensor
) -> dict[str, dict[str, float]]:
    """Per unit: mean joint path length (rad) of the demos, of the closed-loop generation with measured
    features (``pred``, the model's rollout of ``batch``) and with the features frozen at the unit's first
    step, and ``ratio`` = frozen / measured. ``names [B]``: the unit of each sequence."""
    f = model.config.feature_dim
    x = batch["x"]
    frozen = x.clone()
    frozen[:, :, :f] = x[:, :1, :f]
    pred_frozen, _, _ = model.rollout(frozen, batch["start"], batch["lengths"])
    mask = batch["mask"].numpy().astype(bool)

    def path(seq: torch.Tensor) -> np.ndarray:
        j = model.denormalise_joints(torch.cat([x[:, :1, f:], seq[:, :, f:]], dim=1)).numpy()
        steps = np.abs(np.diff(j, axis=1)).sum(-1)
        return (steps * mask).sum(1)

    demo, measured, still = path(batch["y"]), path(pred), path(pred_frozen)
    out: dict[str, dict[str, float]] = {}
    unit = np.array(names)
    for name in sorted(set(names)):
        rows = unit == name
        m = float(measured[rows].mean())
        out[name] = {
            "demo_rad": float(demo[rows].mean()),
            "measured_rad": m,
            "frozen_rad": float(still[rows].mean()),
            "ratio": float(still[rows].mean() / m) if m > 0 else float("nan"),
        }
    return out


@torch.no_grad()
def analyze(policy_dir: str, data: str, out: str) -> dict[str, Any]:
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    policy = load_policy_folder(policy_dir, max_step=1.0)
    model, graph = policy.model, policy.graph
    demos, _ = load_demos(data, policy.encoder)
    seqs = build_sequences(demos, model, whole=False)
    b = seqs.batch(np.arange(len(seqs)))
    pred, states, final_t = model.rollout(b["x"], b["start"], b["lengths"])
    att = model.attractors().numpy()
    final = final_t.numpy()
    lengths = b["lengths"].numpy()

    unit_of = {u.name: u for u in graph.units}
    e_set = set(graph.constraint_pairs())
    in_e: list[float] = []
    not_e: list[float] = []
    for i, p in enumerate(seqs.names):
        for q in graph.units:
            d = float(np.linalg.norm(final[i] - att[model.state_index(q.from_state)]))
            (in_e if (p, q.name) in e_set else not_e).append(d)
    distances = {"in_E": float(np.mean(in_e)), "not_in_E": float(np.mean(not_e)) if not_e else float("nan")}
    distances["ratio"] = distances["in_E"] / distances["not_in_E"] if not_e else float("nan")

    freeze = feature_freeze(model, seqs.names, b, pred)

    valid = np.concatenate([states[i, : lengths[i]].numpy() for i in range(len(seqs))])
    mean, axes, ratio = pca(np.concatenate([valid, att]), 3)

    def proj(x: np.ndarray) -> np.ndarray:
        return (x - mean) @ axes.T

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tab10: Any = plt.get_cmap("tab10")
    colours = dict(zip(graph.unit_names, tab10.colors, strict=False))
    names = ("SHARED",) if model.config.constraint == "single" else model.config.states
    for dim in (2, 3):
        fig = plt.figure(figsize=(6, 5))
        ax: Any = fig.add_subplot(111, projection="3d" if dim == 3 else None)  # 2-D or 3-D axes
        shown = set()
        for i, name in enumerate(seqs.names):
            z = proj(states[i, : lengths[i]].numpy())
            label = name if name not in shown else None
            shown.add(name)
            ax.plot(*z[:, :dim].T, color=colours.get(name, "grey"), lw=0.6, alpha=0.5, label=label)
        za = proj(att)
        ax.scatter(*za[:, :dim].T, marker="*", s=250, c="black", zorder=5)
        for k, n in enumerate(names):
            ax.text(*za[k, :dim], f" {n}", fontsize=9, weight="bold")
        ax.set_xlabel(f"PC1 ({ratio[0] * 100:.0f}%)")
        ax.set_ylabel(f"PC2 ({ratio[1] * 100:.0f}%)")
        if dim == 3:
            ax.set_zlabel(f"PC3 ({ratio[2] * 100:.0f}%)")
        ax.legend(fontsize=7, loc="best")
        ax.set_title(f"hidden states, {model.config.constraint} constraint")
        fig.tight_layout()
        fig.savefig(out_dir / f"pca_{dim}d.png", dpi=110)
        plt.close(fig)
    doc = {
        "policy": str(policy_dir),
        "data": str(data),
        "constraint": model.config.constraint,
        "sequences": len(seqs),
        "explained_variance": ratio.tolist(),
        "distances": distances,
        "feature_freeze": freeze,
        "units": sorted(unit_of),
    }
    atomic_write_json(out_dir / "analysis.json", doc)
    return doc
