"""``visuomotor rl``: the learner on a Gymnasium task with an oracle, vision or blind state (docs/methods.md B2).

The stage loop and its evaluation; the settings are in :mod:`~visuomotor.rl.config`, the rollouts in
:mod:`~visuomotor.rl.rollout`, the costs in :mod:`~visuomotor.rl.task_cost`, the files in
:mod:`~visuomotor.rl.checkpoints`. Each stage trains one linear-Gaussian controller per initial
condition and writes a folder with its
``config.json``, ``controllers/`` (a checkpoint folder), ``results.json`` and plots. Every rollout
(training and test) perturbs the object (Reacher: the target) uniformly within ``perturbation`` metres
of its condition, so a controller must react to what its state shows.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from visuomotor.rl.checkpoints import load_controllers, load_samples, save_controllers, save_samples
from visuomotor.rl.config import CostWeights, RLConfig, config_for_env
from visuomotor.rl.controller import Actor, LinearGaussianController
from visuomotor.rl.costs import SumCost
from visuomotor.rl.learner import ConditionState, new_condition_state, update_condition
from visuomotor.rl.rollout import PUSH_HEIGHT, disc_offset, push_tip_target, rollout
from visuomotor.rl.state import StateBuilder
from visuomotor.rl.task_cost import make_cost
from visuomotor.rl.tasks import GymTask
from visuomotor.training.checkpoint import atomic_write_json


def initial_controller(
    task: GymTask, builder: StateBuilder, condition: int, config: RLConfig
) -> LinearGaussianController:
    """PD control in joint space along inverse-kinematics waypoints of a tip path (Fetch: the gripper's
    position is its joints).

    Pusher and Fetch: the tip moves in straight lines to ``push_standoff`` + 7 cm behind the object
    (nominal position, on the line to the goal, at the push height; 20% of the horizon), to
    ``push_standoff`` behind it (Pusher 8 cm; 30%), then along the push direction until the object would
    reach the goal (95%; a slow push, Pusher's object moves at most ~5 cm/s), and holds (Fetch: up by
    ``approach_height`` first, 5%, then over the first point, 14%) —
    so the first rollouts touch the object and the fitted dynamics see it move. Reacher: hold the start
    posture (the learner has to find the reach).
    """
    T = task.spec.horizon
    n = task.spec.arm_joints
    task.reset(condition, np.zeros(2), seed=0)
    if task.spec.goal_xy is not None:
        zero = np.zeros(2)
        start = task.tip()
        far = push_tip_target(task, condition, zero, depth=-0.07)
        behind = push_tip_target(task, condition, zero)
        goal_off = np.asarray(task.spec.goal_xy) - np.asarray(task.spec.conditions[condition])
        end = push_tip_target(task, condition, goal_off)
        keys = [(0, start), (int(0.2 * T), far), (int(0.3 * T), behind), (int(0.95 * T), end), (T - 1, end)]
        if task.spec.approach_height is not None:  # straight up first: a diagonal rise clips the block
            up = np.array([0.0, 0.0, task.spec.approach_height])
            keys[1:1] = [(int(0.05 * T), start + up), (int(0.14 * T), far + up)]
        path = np.zeros((T, 3))
        for (t0, p0), (t1, p1) in itertools.pairwise(keys):
            s = np.linspace(0.0, 1.0, t1 - t0 + 1)[:, None]
            path[t0 : t1 + 1] = p0[None] + s * (p1 - p0)[None]
        q_target = task.joint_path(path, forward=np.append(end[:2] - behind[:2], 0.0))
        task.reset(condition, np.zeros(2), seed=0)
    else:
        q_target = np.zeros((T, n))
    K = np.zeros((T, task.du, builder.dim))
    jq, jv = builder.layout["joints"], builder.layout["joint_velocities"]
    K[:, :, jq] = -config.kp * np.eye(n)
    K[:, :, jv] = -config.kd * np.eye(n)
    k = config.kp * q_target
    cov = np.repeat(config.init_variance * np.eye(task.du)[None], T, axis=0)
    return LinearGaussianController(K, k, cov)


def train_stage(
    config: RLConfig,
    task: GymTask,
    builder: StateBuilder,
    controllers: list[LinearGaussianController] | None = None,
    feature_targets: list[np.ndarray] | None = None,
    prior_data: list[tuple[np.ndarray, np.ndarray]] | None = None,
    step_mults: list[float] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the learner for ``config.iterations`` on every condition, then the test rollouts.

    ``prior_data``: per condition, trajectories ``(X [N, T, dx], U [N, T, du])`` that seed its dynamics
    prior before the first iteration (they count as no trial: they were run and counted elsewhere).
    ``step_mults``: per condition, the KL step multiplier of the first iteration (default 1)."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([config.seed, 1])
    conds, states, costs = stage_setup(config, task, builder, controllers, feature_targets, prior_data, step_mults)
    trials = dict.fromkeys(conds, 0)
    cost_curve: list[float] = []
    distance_curve: list[float] = []
    t0 = time.perf_counter()
    bar = tqdm(range(config.iterations), desc=f"rl {config.env} {config.state}", unit="it", disable=not progress)
    # Per condition, the sampled controller whose rollouts cost least so far and its iteration (keep="best").
    kept = [(0, s.controller) for s in states]
    for it in bar:
        it_costs, it_dist = [], []
        for i, (c, st, cost) in enumerate(zip(conds, states, costs, strict=True)):
            sampled = st.controller
            rolls = [rollout(task, builder, sampled, c, rng, config.perturbation) for _ in range(config.samples)]
            trials[c] += len(rolls)
            X = np.stack([r.X for r in rolls])
            U = np.stack([r.U for r in rolls])
            update_condition(st, X, U, cost, config.learner, rng)
            it_costs.append(st.history[-1]["cost"])
            if st.history[-1]["cost"] < min((h["cost"] for h in st.history[:-1]), default=np.inf):
                kept[i] = (it, sampled)
            it_dist.append(float(np.mean([r.final_distance for r in rolls])))
        cost_curve.append(float(np.mean(it_costs)))
        distance_curve.append(float(np.mean(it_dist)))
        bar.set_postfix(
            cost=f"{cost_curve[-1]:.3g}",
            dist_cm=f"{100 * distance_curve[-1]:.1f}",
            kl_step=f"{np.mean([s.step_mult for s in states]):.2g}",
        )
    train_seconds = time.perf_counter() - t0
    if config.keep == "last":
        kept = [(config.iterations, s.controller) for s in states]
    final = [ctrl for _, ctrl in kept]
    test = evaluate(config, task, builder, final)
    unseen = evaluate_unseen(config, task, builder, final)
    save_controllers(out / "controllers", final)
    save_samples(out / "samples.safetensors", states)
    doc = stage_document(
        config,
        builder,
        test,
        unseen,
        trials,
        cost_curve,
        distance_curve,
        train_seconds,
        [it for it, _ in kept],
        prior_data,
        states,
    )
    write_stage(out, "rl_stage", config, builder, doc)
    return doc


def stage_setup(
    config: RLConfig,
    task: GymTask,
    builder: StateBuilder,
    controllers: list[LinearGaussianController] | None,
    feature_targets: list[np.ndarray] | None,
    prior_data: list[tuple[np.ndarray, np.ndarray]] | None,
    step_mults: list[float] | None,
) -> tuple[list[int], list[ConditionState], list[SumCost]]:
    """A stage's conditions, the learner's state for each (its start controller — ``controllers`` or
    :func:`initial_controller` —, its first step multiplier and its prior seeded with ``prior_data``) and
    each condition's cost (:func:`train_stage`'s arguments)."""
    conds = list(range(min(config.initial_conditions, task.n_conditions)))
    T = task.spec.horizon
    states = [
        new_condition_state(
            controllers[c] if controllers else initial_controller(task, builder, c, config), config.learner
        )
        for c in conds
    ]
    costs = [
        make_cost(task, builder, c, config.costs, T, None if feature_targets is None else feature_targets[c])
        for c in conds
    ]
    if step_mults is not None:
        for st, mult in zip(states, step_mults, strict=True):
            st.step_mult = float(np.clip(mult, config.learner.min_step_mult, config.learner.max_step_mult))
    if prior_data is not None:
        seed_rng = np.random.default_rng([config.seed, 6])
        for st, (Xp, Up) in zip(states, prior_data, strict=True):
            st.prior.update(Xp, Up, seed_rng)
    return conds, states, costs


def stage_document(
    config: RLConfig,
    builder: StateBuilder,
    test: dict[str, Any],
    unseen: dict[str, Any],
    trials: dict[int, int],
    cost_curve: list[float],
    distance_curve: list[float],
    seconds: float,
    kept_iteration: Any,
    prior_data: list[tuple[np.ndarray, np.ndarray]] | None,
    states: list[ConditionState],
) -> dict[str, Any]:
    """A stage's ``results.json``: the ``--json`` keys, then the test details and the learner's history."""
    return {
        "final_distance_cm": {"mean": test["mean_cm"], "std": test["std_cm"]},
        "trials_per_condition": int(max(trials.values())),
        "cost_per_iteration": cost_curve,
        "train_distance_cm_per_iteration": [100 * d for d in distance_curve],
        "per_condition_cm": test["per_condition_cm"],
        "unseen": unseen,
        "test_rollouts_per_condition": config.test_rollouts,
        "env": config.env,
        "state": config.state,
        "state_dim": builder.dim,
        "samples": config.samples,
        "seconds": seconds,
        "kept": config.keep,
        "kept_iteration": kept_iteration,
        "prior_trajectories": [len(X) for X, _ in prior_data] if prior_data else [0] * len(states),
        "history": [s.history for s in states],
    }


def write_stage(out: Path, kind: str, config: RLConfig, builder: StateBuilder, doc: dict[str, Any]) -> None:
    """A stage folder's ``config.json`` (the full config and the state layout), ``results.json`` and plots."""
    atomic_write_json(out / "config.json", {"kind": kind, "config": asdict(config), "layout": _layout(builder)})
    atomic_write_json(out / "results.json", doc)
    _plots(out, doc)


def evaluate(config: RLConfig, task: GymTask, builder: StateBuilder, controllers: Sequence[Actor]) -> dict[str, Any]:
    """Final distances of ``test_rollouts`` noise-free rollouts per condition (own seeded perturbations)."""
    rng = np.random.default_rng([config.seed, 2])
    per = []
    for c, ctrl in enumerate(controllers):
        d = [
            rollout(task, builder, ctrl, c, rng, config.perturbation, noise=False).final_distance
            for _ in range(config.test_rollouts)
        ]
        per.append([100 * v for v in d])
    flat = np.array(per).reshape(-1)
    return {"mean_cm": float(flat.mean()), "std_cm": float(flat.std()), "per_condition_cm": per}


def evaluate_unseen(config: RLConfig, task: GymTask, builder: StateBuilder, controllers: list[Any]) -> dict[str, Any]:
    """Final distances at the task's held-out object positions (:attr:`TaskSpec.unseen`, none of them an
    initial condition): ``test_rollouts`` noise-free rollouts each, perturbed within ``perturbation`` like
    every other rollout, run by the controller of the nearest condition (one shared policy: the same for
    all). Returns the mean, std, per-position distances (cm) and which condition's controller ran."""
    rng = np.random.default_rng([config.seed, 7])
    conds = np.asarray(task.spec.conditions[: len(controllers)], dtype=np.float64)
    per, nearest = [], []
    for pos in task.spec.unseen:
        c = int(np.argmin(np.linalg.norm(conds - np.asarray(pos), axis=1)))
        shift = np.asarray(pos) - conds[c]
        d = [
            rollout(task, builder, controllers[c], c, rng, config.perturbation, noise=False, shift=shift).final_distance
            for _ in range(config.test_rollouts)
        ]
        per.append([100 * v for v in d])
        nearest.append(c)
    flat = np.array(per).reshape(-1)
    return {
        "mean_cm": float(flat.mean()) if flat.size else float("nan"),
        "std_cm": float(flat.std()) if flat.size else float("nan"),
        "per_position_cm": per,
        "positions": [list(p) for p in task.spec.unseen],
        "controller_of_condition": nearest,
    }


def _layout(builder: StateBuilder) -> dict[str, list[int]]:
    return {k: [v.start, v.stop] for k, v in builder.layout.items()}


def _plots(out: Path, doc: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    trials = np.arange(1, len(doc["cost_per_iteration"]) + 1) * doc["samples"]
    axes[0].plot(trials, doc["cost_per_iteration"], marker="o")
    axes[0].set_xlabel("trials per condition")
    axes[0].set_ylabel("mean sample cost")
    axes[1].plot(trials, doc["train_distance_cm_per_iteration"], marker="o")
    axes[1].set_xlabel("trials per condition")
    axes[1].set_ylabel("final distance (cm)")
    fig.suptitle(f"{doc['env']} {doc['state']}")
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=100)
    plt.close(fig)


# Moved to their own modules (config, rollout, task_cost, checkpoints); still importable from here.
__all__ = [
    "PUSH_HEIGHT",
    "CostWeights",
    "RLConfig",
    "config_for_env",
    "disc_offset",
    "evaluate",
    "evaluate_unseen",
    "json",
    "load_controllers",
    "load_samples",
    "make_cost",
    "push_tip_target",
    "rollout",
    "save_controllers",
    "save_samples",
    "train_stage",
]
