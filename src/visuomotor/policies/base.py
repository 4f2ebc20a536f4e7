"""The policy contract the closed-loop runner uses."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from visuomotor.envs.task_graph import UnitSegment


@runtime_checkable
class Policy(Protocol):
    """``reset(seed)`` at the start of an episode, then ``act(observation) -> joint targets [J]``: the
    next proprioceptive state, which the runner turns into the robot's command. A controller that gives
    the robot's commands themselves (a scripted expert of a Cartesian robot) says so with an attribute
    ``predicts = "command"``."""

    def reset(self, seed: int) -> None: ...

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray: ...

    def units(self, total_steps: int) -> list[UnitSegment]:
        """The units the episode went through so far (labelled or decoded)."""
        ...
