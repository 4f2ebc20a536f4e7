"""Choosing among policy candidates by closed-loop validation episodes (the demo's ``select`` section).

One LSTM's closed loop is fragile in its training seed: trained on the same data and encoder, one seed
loses a few start positions that the next one solves (docs/numerics.md). The demo therefore trains
``candidates`` LSTMs (candidate k: seed + 1000 k, otherwise ``train-policy``'s run) and keeps the one
that succeeds in the most validation episodes: random starts off the evaluation's cells, in the trained
scene and with the disturbed condition's shove, under seeds of their own. The episodes the demo reports
(its four conditions, seeds from the run's seed) are never looked at.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from visuomotor.envs import condition_positions, make_task_env, task_geometry
from visuomotor.envs.names import Task
from visuomotor.policies.train import PolicyTrainConfig, train_policy
from visuomotor.runtime.rollout import rollout
from visuomotor.runtime.run import load_policy
from visuomotor.runtime.workers import worker_pool
from visuomotor.training.checkpoint import atomic_write_json, replace_folder_with_copy
from visuomotor.training.loop import candidate_seed

#: The validation conditions, each with the offset of its episodes' seeds from ``PolicySelectConfig.seed``.
VALIDATION = (("trained", 0), ("disturbed", 10000))


@dataclass
class PolicySelectConfig:
    """How the demo chooses its policy among candidates (1 candidate: no choice, no validation)."""

    #: LSTMs trained, candidate k with seed + 1000 k; the one with the most validation successes is kept
    #: (ties: the lower k). The candidates stay in ``OUT/policy.candidates/``.
    candidates: int = 1
    #: Validation episodes per condition (the trained scene, and the disturbed condition's shove).
    episodes: int = 25
    #: The first trained validation episode's seed (disturbed: 10000 more), apart from the evaluation's.
    seed: int = 10000
    #: Each validation start keeps at least this distance (m) from every trained and held-out start (on
    #: compound-push's starts, just under 1 cm can be kept: halfway between a grid and a held-out cell).
    min_distance: float = 0.004

    def __post_init__(self) -> None:
        if self.candidates < 1 or self.episodes < 1:
            raise ValueError(
                f"PolicySelectConfig.candidates and episodes must be >= 1, got {self.candidates} and {self.episodes}"
            )
        if self.seed < 0:
            raise ValueError(f"PolicySelectConfig.seed must be >= 0, got {self.seed}")
        if not 0.0 <= self.min_distance < float("inf"):
            raise ValueError(f"PolicySelectConfig.min_distance must be finite and >= 0 m, got {self.min_distance}")


def validation_positions(
    n: int, seed: int, min_distance: float, task: Task = "compound-push"
) -> list[tuple[float, float]]:
    """``n`` start positions drawn uniformly over the start grid's square (``seed``), each at least
    ``min_distance`` from every trained and held-out start."""
    geometry = task_geometry(task)
    test = np.array(condition_positions("trained", geometry) + condition_positions("heldout", geometry))
    lo, hi = min(geometry.grid), max(geometry.grid)
    rng = np.random.default_rng(seed)
    out: list[tuple[float, float]] = []
    for _ in range(1000 * n):  # a distance no start can keep would otherwise draw forever
        p = rng.uniform(lo, hi, 2)
        if np.min(np.linalg.norm(test - p, axis=1)) >= min_distance:
            out.append((float(p[0]), float(p[1])))
            if len(out) == n:
                return out
    raise ValueError(
        f"PolicySelectConfig.min_distance {min_distance} m: too few starts keep it from every trained and "
        f"held-out start ({len(out)} of {n} in {1000 * n} draws); lower it"
    )


def validate_policy(
    folder: str, config: PolicySelectConfig, task: Task = "compound-push", image_size: int = 64
) -> dict[str, Any]:
    """Successes of the policy in ``folder`` on the validation episodes, per condition and in all, on one
    PyTorch thread (as the demo's evaluation)."""
    torch.set_num_threads(1)
    env = make_task_env(task, image_size=image_size)
    doc: dict[str, Any] = {}
    try:
        policy = load_policy(folder, env, task)
        for condition, offset in VALIDATION:
            base = config.seed + offset
            starts = validation_positions(config.episodes, base, config.min_distance, task)
            results = [
                rollout(env, policy, base + i, {"condition": condition, "position": p}) for i, p in enumerate(starts)
            ]
            doc[condition] = sum(r.success for r in results)
    finally:
        env.close()
    doc["successes"] = sum(doc[c] for c, _ in VALIDATION)
    return doc


def train_and_select(
    policy: PolicyTrainConfig,
    config: PolicySelectConfig,
    task: Task = "compound-push",
    image_size: int = 64,
    workers: int = 2,
    progress: bool = True,
) -> dict[str, Any] | None:
    """Train ``config.candidates`` policies of ``policy`` into ``OUT.candidates/k``, validate each
    (:func:`validate_policy`, ``workers`` at a time in fresh processes) and put the one with the most
    successes in ``policy.out``. Returns ``candidates.json``'s document: ``{"candidates": [{"index",
    "seed", "trained", "disturbed", "successes"}], "chosen"}``; with one candidate, ``None`` (the policy
    trained straight into ``policy.out``, nothing validated)."""
    if config.candidates == 1:
        train_policy(policy, progress=progress)
        return None
    out = Path(policy.out)
    if (out / "config.json").is_file() and not policy.overwrite:
        raise FileExistsError(
            f"{out} holds a finished checkpoint; choose another --out, or pass --overwrite to replace it"
        )
    root = out.with_name(out.name + ".candidates")
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    seeds = [candidate_seed(policy.seed, k) for k in range(config.candidates)]
    for k, seed in enumerate(seeds):
        train_policy(replace(policy, out=str(root / str(k)), seed=seed, overwrite=False), progress=progress)
    with worker_pool(max(1, min(workers, config.candidates))) as pool:
        futures = [
            pool.submit(validate_policy, str(root / str(k)), config, task, image_size) for k in range(len(seeds))
        ]
        scores = [f.result() for f in futures]
    doc: dict[str, Any] = {
        "candidates": [{"index": k, "seed": s, **score} for k, (s, score) in enumerate(zip(seeds, scores, strict=True))]
    }
    chosen = max(doc["candidates"], key=lambda c: (c["successes"], -c["index"]))
    doc["chosen"] = chosen["index"]
    atomic_write_json(root / "candidates.json", doc)
    replace_folder_with_copy(root / str(chosen["index"]), out)
    if progress:
        print(
            f"policy: candidate {chosen['index']} of {len(seeds)} ({[c['successes'] for c in doc['candidates']]} "
            f"of {2 * config.episodes} validation episodes)",
            flush=True,
        )
    return doc
