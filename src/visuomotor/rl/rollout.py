"""Rollouts of an RL actor (a linear-Gaussian controller or the GPS policy) on a Gymnasium task, the
object (Reacher: the target) perturbed around its initial condition."""

from __future__ import annotations

import numpy as np

from visuomotor.rl.controller import Actor
from visuomotor.rl.state import StateBuilder
from visuomotor.rl.tasks import GymTask, Rollout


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
    ``push_standoff - depth`` m behind it along the push direction (from the nominal object to the goal),
    at the task's push height (Pusher: :data:`PUSH_HEIGHT`)."""
    nominal = np.asarray(task.spec.conditions[condition], dtype=np.float64)
    goal = task.goal_xy(condition, np.zeros(2))
    direction = (goal - nominal) / max(float(np.linalg.norm(goal - nominal)), 1e-9)
    xy = nominal + offset - (task.spec.push_standoff - depth) * direction
    return np.array([xy[0], xy[1], task.spec.push_height])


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
