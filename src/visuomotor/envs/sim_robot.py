"""The simulated compound-push arm as a plain :class:`~visuomotor.robot.Robot`, with the runner's hooks.

``run --robot visuomotor.envs.sim_robot:SimRobot --robot-option condition=heldout``: episode ``i``
resets the task with seed ``seed + i`` at the condition's ``i``-th start position (cycling), as
``run --task compound-push`` does, or always at ``position`` (``--robot-option position=[0,0.04]``);
``success()`` is the task's (block in the goal, arm at home). :class:`FetchSimRobot` does the same for a
Fetch task: a robot commanded in Cartesian displacements (its ``command_space``).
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


class FetchSimRobot:
    """A Fetch task (``fetch-pick-place`` or ``fetch-push``) behind the robot protocol: its ``joints`` are
    the task's (grip site xyz in the table frame, finger opening, last finger command), its commands
    Fetch's displacement actions, as its ``command_space`` declares."""

    def __init__(
        self,
        task: str = "fetch-pick-place",
        condition: str = "trained",
        seed: int = 0,
        image_size: int = 64,
        position: tuple[float, float] | list[float] | None = None,
    ) -> None:
        from visuomotor.envs.fetch import FETCH_ENVS

        if task not in FETCH_ENVS:
            raise ValueError(f"FetchSimRobot: task must be one of {sorted(FETCH_ENVS)}, got {task!r}")
        if condition not in CONDITIONS:
            raise ValueError(f"FetchSimRobot: condition must be one of {list(CONDITIONS)}, got {condition!r}")
        self.env = FETCH_ENVS[task](image_size=int(image_size))
        self.command_space = self.env.command_space
        self.condition, self.seed = condition, int(seed)
        pool = condition_positions(condition, self.env.task)
        self.positions = pool if position is None else [(float(position[0]), float(position[1]))]
        self.reset(0)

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
        return self._obs

    def command(self, command: np.ndarray) -> np.ndarray:
        self._obs, _, _, _, self._info = self.env.step(np.asarray(command, dtype=np.float64))
        return np.asarray(command)

    def reset(self, episode: int) -> None:
        x, y = self.positions[int(episode) % len(self.positions)]
        options = {"condition": self.condition, "position": (x, y)}
        self._obs, self._info = self.env.reset(seed=self.seed + int(episode), options=options)

    def success(self) -> bool:
        return bool(self._info["is_success"])

    def close(self) -> None:
        self.env.close()
