"""The robot interface the closed-loop runner drives; the simulation and a user's robot implement it.

A robot is observed (camera image + joint angles) and commanded with absolute joint position targets
once per control period. Every command goes through :func:`clamp_command` first: joint limits, then a
maximum change per step relative to the measured joints, so a learned policy can never ask for a jump.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


class UnsafeCommandError(ValueError):
    """A command that must not reach a robot (NaN, infinite, or of the wrong shape)."""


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


def clamp_command(
    targets: np.ndarray,
    current: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    max_step: float,
) -> tuple[np.ndarray, bool]:
    """Clamp joint targets to ``[lower, upper]`` and to ``current +- max_step``.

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
