"""The simulated compound-push arm as a plain :class:`~visuomotor.robot.Robot`, with the runner's hooks.

``run --robot visuomotor.envs.sim_robot:SimRobot --robot-option condition=heldout``: episode ``i``
resets the task with seed ``seed + i`` at the condition's ``i``-th start position (cycling), as
``run --task compound-push`` does, or always at ``position`` (``--robot-option position=[0,0.04]``);
``success()`` is the task's (block in the goal, arm at home).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from visuomotor.envs.compound_push import CompoundPushEnv, condition_positions
from visuomotor.envs.names import CONDITIONS


class SimRobot:
    """compound-push behind the robot protocol only: ``observe``, ``command`` and the hooks."""

    def __init__(
        self,
        condition: str = "trained",
        seed: int = 0,
        image_size: int = 64,
        position: tuple[float, float] | list[float] | None = None,
    ) -> None:
        if condition not in CONDITIONS:
            raise ValueError(f"SimRobot: condition must be one of {list(CONDITIONS)}, got {condition!r}")
        self.condition, self.seed = condition, int(seed)
        if position is not None and len(position) != 2:
            raise ValueError(f"SimRobot: position is the block's start [x, y] in metres, got {position!r}")
        self.positions = (
            condition_positions(condition) if position is None else [(float(position[0]), float(position[1]))]
        )
        self.env = CompoundPushEnv(image_size=int(image_size))
        self.env.reset(seed=self.seed, options=self.options(0))

    def options(self, episode: int) -> dict[str, Any]:
        x, y = self.positions[episode % len(self.positions)]
        return {"condition": self.condition, "position": (float(x), float(y))}

    @property
    def control_period(self) -> float:
        return self.env.control_period

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.env.joint_limits

    @property
    def max_joint_step(self) -> float:
        return self.env.max_joint_step

    def observe(self) -> dict[str, np.ndarray]:
        return self.env.observe()

    def command(self, targets: np.ndarray) -> np.ndarray:
        return self.env.command(targets)

    def reset(self, episode: int) -> None:
        self.env.reset(seed=self.seed + int(episode), options=self.options(int(episode)))

    def success(self) -> bool:
        return bool(self.env._info()["is_success"])

    def close(self) -> None:
        self.env.close()
