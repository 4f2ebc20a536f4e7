"""``visuomotor rl``: the learner on a Gymnasium task with an oracle, vision or blind state (METHODS B2).

Each stage trains one linear-Gaussian controller per initial condition and writes a folder with its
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

from visuomotor.rl.config import CostWeights, RLConfig
from visuomotor.rl.controller import Actor, LinearGaussianController
from visuomotor.rl.costs import ActionCost, DistanceCost, SumCost
from visuomotor.rl.learner import ConditionState, new_condition_state, update_condition
from visuomotor.rl.state import StateBuilder
from visuomotor.rl.tasks import GymTask, Rollout
from visuomotor.training.checkpoint import (
    CheckpointError,
    atomic_write_json,
    load_tensors,
    read_checkpoint_config,
    save_checkpoint,
)


def config_for_env(env: str, **overrides: Any) -> RLConfig:
    """An :class:`RLConfig` with the environment's preset (``configs/rl/<env>.json``), then ``overrides``
    (``None`` values skipped)."""
    from visuomotor.configs import load_preset, preset_names

    preset = load_preset("rl", env) if env in preset_names("rl") else {}
    kw = {**preset, **{k: v for k, v in overrides.items() if v is not None}}
    return RLConfig(env=env, **kw)


#: The nested settings of :class:`RLConfig` that ``--set GROUP.FIELD=VALUE`` reaches.
GROUPS = ("learner", "costs", "policy")


def apply_overrides(config: RLConfig, pairs: list[str]) -> RLConfig:
    """``config`` with ``FIELD=VALUE`` settings applied (``rl --set``): a field of :class:`RLConfig`
    (``init_variance``), of its :class:`LearnerConfig` (``learner.kl_step``), of its
    :class:`CostWeights` (``costs.tip_object``) or of its GPS :class:`PolicyConfig` (``policy.hidden``);
    each value is converted to the field's type and the result is validated as a new config would be."""
    top = asdict(config)
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep:
            raise ValueError(f"--set takes FIELD=VALUE, got {pair!r}")
        group, _, name = key.rpartition(".")
        if group not in ("", *GROUPS):
            raise ValueError(
                f"unknown setting {key!r}: use a field of RLConfig, learner.FIELD, costs.FIELD or policy.FIELD"
            )
        target = top if not group else top[group]
        if name not in target or (not group and name in GROUPS):
            known = sorted(k for k in target if k not in GROUPS)
            raise ValueError(f"unknown setting {key!r}; {group or 'RLConfig'} has {known}")
        current = target[name]
        try:
            target[name] = _parse_bool(raw) if isinstance(current, bool) else type(current)(raw)
        except ValueError as err:
            raise ValueError(f"--set {key}: {raw!r} is not of type {type(current).__name__}") from err
    return RLConfig(**top)


def _parse_bool(raw: str) -> bool:
    """``true/false``, ``yes/no``, ``on/off``, ``1/0`` (any case); anything else is an error, never False."""
    value = {"1": True, "true": True, "yes": True, "on": True, "0": False, "false": False, "no": False, "off": False}
    if raw.lower() not in value:
        raise ValueError(f"{raw!r} is not a boolean")
    return value[raw.lower()]


def disc_offset(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A point uniform in the disc of ``radius`` around 0."""
    r = radius * np.sqrt(rng.uniform())
    a = rng.uniform(0, 2 * np.pi)
    return np.array([r * np.cos(a), r * np.sin(a)])


#: Tip height for pushing (m): Pusher's table is the plane z = -0.325 and its object a cylinder (radius
#: and half-height 5 cm) standing on it, centred at z = -0.275. The palm, held level
#: (:meth:`GymTask.joint_target` with ``forward``), pushes the object's side 1.5 cm above its centre, the
#: fingers on either side of it. (At -0.215, above the object's top, the palm stood upright with its
#: lower end on the table and caught the object with one finger, which slid off: docs/rl.md.)
PUSH_HEIGHT = -0.26


def push_tip_target(task: GymTask, condition: int, offset: np.ndarray, depth: float = 0.0) -> np.ndarray:
    """Where the tip stands to push an object at ``conditions[condition] + offset`` towards the goal:
    ``0.08 - depth`` m behind it along the push direction (from the nominal object to the goal), at the
    object's height."""
    nominal = np.asarray(task.spec.conditions[condition], dtype=np.float64)
    goal = task.goal_xy(condition, np.zeros(2))
    direction = (goal - nominal) / max(float(np.linalg.norm(goal - nominal)), 1e-9)
    xy = nominal + offset - (0.08 - depth) * direction
    return np.array([xy[0], xy[1], PUSH_HEIGHT])


def rollout(
    task: GymTask,
    builder: StateBuilder,
    controller: Actor,
    condition: int,
    rng: np.random.Generator,
    perturbation: float,
    noise: bool = True,
    images: bool = False,
    shift: np.ndarray | None = None,
) -> Rollout:
    """Run one rollout of ``controller``; the object (target) perturbed within ``perturbation`` around
    ``conditions[condition] + shift`` (``shift`` places it at a position no condition has)."""
    offset = disc_offset(rng, perturbation)
    if shift is not None:
        offset = offset + np.asarray(shift, dtype=np.float64)
    task.reset(condition, offset, seed=int(rng.integers(2**31)))
    builder.reset()
    T = controller.T
    X = np.zeros((T, builder.dim))
    U = np.zeros((T, controller.du))
    obj = np.zeros((T, 2))
    tip = np.zeros((T, task.spec.tip_dims))
    frames = []
    for t in range(T):
        X[t] = builder()
        obj[t] = task.object_xy() if task.spec.goal_xy is not None else task.tip()[:2]
        tip[t] = task.tip()
        if images:
            frames.append(
                builder.last_image if builder.last_image is not None and builder.kind == "vision" else task.render()
            )
        eps = rng.standard_normal(controller.du) if noise else None
        U[t] = task.step(controller.act(t, X[t], eps))
    return Rollout(
        X, U, obj, tip, task.goal_xy(condition, offset), condition, offset, np.stack(frames) if images else None
    )


def make_cost(
    task: GymTask,
    builder: StateBuilder,
    condition: int,
    weights: CostWeights,
    T: int,
    feature_target: np.ndarray | None,
) -> SumCost:
    """The cost of one condition and state kind (sec. V of the paper; METHODS B2):

    - oracle: tip to object + object to goal (Reacher: tip to target) + torque;
    - vision: feature points to their goal-image values + tip to the push-end position + torque;
    - blind: tip to the push-end position + torque.
    """
    w = weights
    du = task.du
    terms: list[Any] = [ActionCost(weight=w.torque, per_dim=np.ones(du))]
    tip_xy = builder.select("tip")[:2]
    dist: dict[str, Any] = {"l2": w.l2, "l1": w.l1, "alpha": w.alpha, "final_weight": w.final_weight}
    pusher = task.spec.goal_xy is not None
    if builder.kind == "oracle":
        obj = builder.select("object")
        if pusher:
            terms.append(DistanceCost(tip_xy - obj, np.zeros(2), weight=w.tip_object, name="tip_object", **dist))
            goal = np.asarray(task.spec.goal_xy)
            terms.append(DistanceCost(obj, goal, weight=w.object_goal, name="object_goal", **dist))
        else:
            terms.append(DistanceCost(tip_xy - obj, np.zeros(2), weight=w.object_goal, name="tip_target", **dist))
        return SumCost(terms)
    # Vision and blind: the tip's target is where a push towards the goal ends (Reacher: the nominal target).
    if pusher:
        end = push_tip_target(
            task, condition, np.asarray(task.spec.goal_xy) - np.asarray(task.spec.conditions[condition])
        )
        target = end[:2]
    else:
        target = np.asarray(task.spec.conditions[condition])
    ramp = w.target_ramp
    terms.append(DistanceCost(tip_xy, target, weight=w.tip_target, name="tip_target", ramp=ramp, **dist))
    if builder.kind == "vision":
        if feature_target is None:
            raise ValueError("the vision cost needs feature-point targets (from an image of the goal)")
        terms.append(
            DistanceCost(
                builder.select("features"),
                feature_target,
                weight=w.features,
                name="features",
                ramp=ramp,
                **dist,
            )
        )
    return SumCost(terms)


def initial_controller(
    task: GymTask, builder: StateBuilder, condition: int, config: RLConfig
) -> LinearGaussianController:
    """PD control in joint space along inverse-kinematics waypoints of a tip path.

    Pusher: the tip moves in straight lines to 15 cm behind the object (nominal position, on the line
    to the goal; 20% of the horizon), to 8 cm behind it (30%), then along the push direction until the
    object would reach the goal (95%; a slow push, Pusher's object moves at most ~5 cm/s), and holds —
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
        path = np.zeros((T, 3))
        for (t0, p0), (t1, p1) in itertools.pairwise(keys):
            s = np.linspace(0.0, 1.0, t1 - t0 + 1)[:, None]
            path[t0 : t1 + 1] = p0[None] + s * (p1 - p0)[None]
        direction = np.append(end[:2] - behind[:2], 0.0)
        q_target = np.zeros((T, n))
        for t in range(T):  # each solve starts from the previous one: a smooth joint path
            q_target[t] = task.joint_target(path[t], forward=direction)
            task.data.qpos[:n] = q_target[t]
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


def save_controllers(folder: str | Path, controllers: Sequence[LinearGaussianController]) -> None:
    """A checkpoint folder (``config.json`` + ``model.safetensors``, :func:`save_checkpoint`) holding each
    condition's ``K``, ``k`` and ``cov`` in float64, bit for bit."""
    import torch

    tensors = {}
    for i, c in enumerate(controllers):
        tensors.update({f"c{i}.{n}": torch.from_numpy(np.ascontiguousarray(getattr(c, n))) for n in ("K", "k", "cov")})
    shape = {"count": len(controllers), "T": controllers[0].T, "du": controllers[0].du, "dx": controllers[0].K.shape[2]}
    save_checkpoint(folder, "controllers", "linear_gaussian", shape, tensors)


def save_samples(path: Path, states: list[ConditionState]) -> None:
    """The trajectories each condition's dynamics prior holds at the end of a stage (its last
    ``learner.prior_max_samples`` rollouts, ``X [N, T, dx]``, ``U [N, T, du]``), for a later stage to
    start from (:func:`load_samples`; GPS's first S-step and prior)."""
    from safetensors.numpy import save_file

    tensors = {}
    for i, st in enumerate(states):
        if st.prior.X is not None and st.prior.U is not None:
            tensors.update({f"c{i}.X": np.ascontiguousarray(st.prior.X), f"c{i}.U": np.ascontiguousarray(st.prior.U)})
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(path)


def load_samples(path: str | Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per condition ``(X, U)`` as :func:`save_samples` wrote them."""
    from safetensors.numpy import load_file

    t = load_file(str(path))
    n = len({k.split(".")[0] for k in t})
    return [(t[f"c{i}.X"], t[f"c{i}.U"]) for i in range(n)]


def load_controllers(folder: str | Path) -> list[LinearGaussianController]:
    """The controllers :func:`save_controllers` wrote. A run folder from before the checkpoint folders
    (``controllers.safetensors`` beside where the folder goes) is converted on first read."""
    folder = Path(folder)
    legacy = folder.with_suffix(".safetensors")
    if not folder.is_dir() and legacy.is_file():
        from safetensors.numpy import load_file

        t = load_file(str(legacy))
        n = len({k.split(".")[0] for k in t})
        save_controllers(
            folder, [LinearGaussianController(t[f"c{i}.K"], t[f"c{i}.k"], t[f"c{i}.cov"]) for i in range(n)]
        )
    doc = read_checkpoint_config(folder, "controllers")
    t = {k: v.numpy() for k, v in load_tensors(folder / "model.safetensors").items()}
    try:
        return [
            LinearGaussianController(t[f"c{i}.K"], t[f"c{i}.k"], t[f"c{i}.cov"])
            for i in range(int(doc["config"]["count"]))
        ]
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(
            f"{folder}: the weights do not hold the controllers config.json describes ({exc})"
        ) from exc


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


__all__ = [
    "CostWeights",
    "RLConfig",
    "apply_overrides",
    "evaluate",
    "evaluate_unseen",
    "json",
    "load_controllers",
    "rollout",
    "train_stage",
]
