"""How closely a policy's closed-loop joint trajectory follows the expert's from the same start.

The policy and the scripted expert each run one episode from the same seed and start position; the
joint trajectories are compared step by step over the expert's episode (a trajectory that ends early is
held at its last posture). The reference is a policy that never moves (it holds the start posture):
``ratio = rmse(policy) / rmse(hold)`` is 0 for a perfect copy of the expert and 1 for a robot that stands
still. Step-by-step comparison also charges timing differences (a policy that pushes in one
continuous stroke finishes earlier than the expert and is charged for it), so the time-aligned RMSE
(dynamic time warping: each step of the expert's matched, in order, to a step of the policy's; see
:func:`dtw_rmse`) is reported beside it: ``dtw_ratio`` compares the path, ``ratio`` the path and
its timing.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from visuomotor.envs import make_expert
from visuomotor.policies.base import Policy
from visuomotor.runtime.rollout import rollout


def _rmse(a: np.ndarray, ref: np.ndarray) -> float:
    n = len(ref)
    if len(a) < n:  # an episode that stopped early holds its last posture
        a = np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)])
    return float(np.sqrt(np.mean((a[:n] - ref) ** 2)))


def dtw_rmse(a: np.ndarray, ref: np.ndarray) -> float:
    """Time-aligned RMSE of ``a [M, J]`` against ``ref [N, J]``: every reference step is matched to one
    step of ``a``, in order (monotone, a step of ``a`` may serve several reference steps and steps of
    ``a`` may go unmatched), minimising the summed squared distance (dynamic time warping with the
    reference as the time axis); the mean is over the reference's steps and joints, so a trajectory that
    stands still scores the same whatever its length."""
    cost = ((ref[:, None, :] - a[None, :, :]) ** 2).sum(-1)  # [N, M]
    total = cost[0].copy()
    for i in range(1, len(ref)):
        total = cost[i] + np.minimum.accumulate(total)
    return float(np.sqrt(total.min() / (len(ref) * ref.shape[1])))


def trajectory_rmse(
    env: gym.Env,
    policy: Policy,
    seed: int,
    position: tuple[float, float],
    condition: str = "trained",
    task: str = "compound-push",
    expert: Any = None,
) -> dict[str, Any]:
    """Joint RMSE (the task's joint units: rad for ``compound-push``) of ``policy`` and of holding the
    start posture, against ``task``'s expert episode (its config ``expert``, None: the default) on
    ``env`` from the same seed and start position."""
    options = {"condition": condition, "position": (float(position[0]), float(position[1]))}
    reference = rollout(env, make_expert(task, env.unwrapped, expert), seed, options, record=True).episode
    run = rollout(env, policy, seed, options, record=True).episode
    assert reference is not None and run is not None
    ref = reference.joints.astype(np.float64)
    joints = run.joints.astype(np.float64)
    policy_rmse, policy_dtw = _rmse(joints, ref), dtw_rmse(joints, ref)
    # Standing still is one posture: any alignment matches it to every step, so both RMSEs agree.
    hold_rmse = hold_dtw = _rmse(ref[:1], ref)
    return {
        "seed": int(seed),
        "position": [float(position[0]), float(position[1])],
        "expert_steps": len(ref),
        "policy_steps": len(run.joints),
        "policy_rmse_rad": policy_rmse,
        "hold_rmse_rad": hold_rmse,
        "ratio": policy_rmse / max(hold_rmse, 1e-12),
        "policy_dtw_rmse_rad": policy_dtw,
        "hold_dtw_rmse_rad": hold_dtw,
        "dtw_ratio": policy_dtw / max(hold_dtw, 1e-12),
    }
