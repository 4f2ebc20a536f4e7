"""The cost of each state kind on a task (sec. V of the paper; docs/methods.md B2), built from the cost terms of
:mod:`visuomotor.rl.costs`."""

from __future__ import annotations

from typing import Any

import numpy as np

from visuomotor.rl.config import CostWeights
from visuomotor.rl.costs import ActionCost, DistanceCost, SumCost
from visuomotor.rl.rollout import push_tip_target
from visuomotor.rl.state import StateBuilder
from visuomotor.rl.tasks import GymTask


def make_cost(
    task: GymTask,
    builder: StateBuilder,
    condition: int,
    weights: CostWeights,
    T: int,
    feature_target: np.ndarray | None,
) -> SumCost:
    """The cost of one condition and state kind (sec. V of the paper; docs/methods.md B2):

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
