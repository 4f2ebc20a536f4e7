"""The robot interface the closed-loop runner drives; the simulation and a user's robot implement it.

A robot is observed (camera image + joint angles) and commanded with absolute joint position targets
once per control period. Every command goes through :func:`clamp_command` first: joint limits, then a
maximum change per step relative to the measured joints, so a learned policy can never ask for a jump.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np


class UnsafeCommandError(ValueError):
    """A command that must not reach a robot (NaN, infinite, or of the wrong shape)."""


@dataclass(frozen=True)
class CommandSpace:
    """How a robot takes the next proprioceptive state that a policy predicts (``joints [J]``).

    ``joint_position``: the command is that state itself, absolute joint targets (the robot clamps them,
    :func:`clamp_command`). ``cartesian_delta`` (e.g. Fetch): the command is the displacement of the
    proprioceptive entries ``delta_dims`` divided by ``scale`` (metres per unit command), followed by the
    entries ``absolute_dims`` as predicted (a gripper command), all clipped to ``[low, high]``.
    """

    kind: Literal["joint_position", "cartesian_delta"] = "joint_position"
    delta_dims: tuple[int, ...] = ()
    scale: float = 1.0
    absolute_dims: tuple[int, ...] = ()
    low: float = -1.0
    high: float = 1.0

    def __post_init__(self) -> None:
        if self.kind == "cartesian_delta" and (not self.delta_dims or not 0 < self.scale < float("inf")):
            raise ValueError(f"CommandSpace: cartesian_delta needs delta_dims and a positive scale, got {self}")

    def step_bounds(self, joints: int, max_step: float) -> np.ndarray:
        """The largest change per step of each proprioceptive entry that a command can ask for."""
        if self.kind == "joint_position":
            return np.full(joints, float(max_step))
        bound = np.full(joints, np.inf)
        bound[list(self.delta_dims)] = self.scale * max(abs(self.low), abs(self.high))
        return bound

    def hold(self, current: np.ndarray) -> np.ndarray:
        """The command that keeps the robot where ``current`` (``[J]``) says it is: the safe stop's."""
        return self.command(current, current)

    def command(self, target: np.ndarray, current: np.ndarray) -> np.ndarray:
        """The robot's command for reaching ``target`` from ``current`` (both ``[J]``)."""
        t, c = np.asarray(target, dtype=np.float64), np.asarray(current, dtype=np.float64)
        if t.shape != c.shape or not (np.all(np.isfinite(t)) and np.all(np.isfinite(c))):
            raise UnsafeCommandError(f"command target {t.tolist()} from {c.tolist()}: not finite or wrong shape")
        if self.kind == "joint_position":
            return t
        d, a = list(self.delta_dims), list(self.absolute_dims)
        # float32 as the action space declares, so that what is sent is what is recorded
        return np.clip(np.concatenate([(t[d] - c[d]) / self.scale, t[a]]), self.low, self.high).astype(np.float32)

    def target(self, command: np.ndarray, current: np.ndarray) -> np.ndarray:
        """The proprioceptive state ``[J]`` that ``command`` asks for from ``current``: the inverse of
        :meth:`command`, for a controller that gives the robot's commands themselves (``predicts``)."""
        c = np.asarray(current, dtype=np.float64)
        if self.kind == "joint_position":
            return np.asarray(command, dtype=np.float64)
        u, d, a = np.asarray(command, dtype=np.float64), list(self.delta_dims), list(self.absolute_dims)
        if u.shape != (len(d) + len(a),):
            raise UnsafeCommandError(f"command {u.tolist()}: expected {len(d) + len(a)} values")
        t = c.copy()
        t[d] = c[d] + u[: len(d)] * self.scale
        t[a] = u[len(d) :]
        return t


@runtime_checkable
class Robot(Protocol):
    """What a robot offers the runner. Shapes: image ``[H, W, 3]`` uint8, joints ``[J]`` float32."""

    @property
    def control_period(self) -> float:
        """Seconds between two commands (0.1 s for the built-in task: 10 steps/s as in the paper)."""
        ...

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper joint limits ``[J]`` (rad)."""
        ...

    @property
    def max_joint_step(self) -> float:
        """Largest allowed change of a joint target per control period (rad)."""
        ...

    def observe(self) -> dict[str, np.ndarray]:
        """The latest observation ``{"image": uint8 [H, W, 3], "joints": float32 [J]}``."""
        ...

    def command(self, targets: np.ndarray) -> np.ndarray:
        """Clamp ``targets`` ``[J]``, send them, wait one control period; return what was sent."""
        ...


def command_space_of(robot: object) -> CommandSpace:
    """The robot's :class:`CommandSpace` (its optional ``command_space`` attribute; joint targets without)."""
    space = getattr(robot, "command_space", None)
    if space is None:
        return CommandSpace()
    if not isinstance(space, CommandSpace):
        raise TypeError(f"{type(robot).__name__}.command_space must be a visuomotor.robot.CommandSpace, got {space!r}")
    return space


def clamp_command(
    targets: np.ndarray,
    current: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    max_step: float | np.ndarray,
) -> tuple[np.ndarray, bool]:
    """Clamp joint targets to ``[lower, upper]`` and to ``current +- max_step`` (one bound, or one per
    entry: :meth:`CommandSpace.step_bounds`).

    Returns the safe targets (float64 ``[J]``) and whether anything was changed. Raises
    :class:`UnsafeCommandError` for a wrong shape or a non-finite target or measured joint, which no
    clamp can repair.
    """
    t = np.asarray(targets, dtype=np.float64)
    cur = np.asarray(current, dtype=np.float64)
    if t.shape != cur.shape:
        raise UnsafeCommandError(f"joint command has shape {t.shape}, the robot has {cur.shape[0]} joints")
    if not np.all(np.isfinite(t)):
        raise UnsafeCommandError(f"joint command contains NaN or inf: {t.tolist()}; the robot was not moved")
    if not np.all(np.isfinite(cur)):  # a faulty joint reading: the step bound around it means nothing
        raise UnsafeCommandError(f"measured joints contain NaN or inf: {cur.tolist()}; the robot was not moved")
    safe = np.clip(t, lower, upper)
    safe = np.clip(safe, cur - max_step, cur + max_step)
    # The step clamp can leave a limit when the measured joint sits just outside it.
    safe = np.clip(safe, lower, upper)
    # float32 commands round by ~1e-7 rad; only a real change counts as clamping.
    return safe, bool(np.any(np.abs(safe - t) > 1e-6))
