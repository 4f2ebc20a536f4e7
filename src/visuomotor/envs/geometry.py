"""The task's geometry: every constant that defines success for a reported figure.

All lengths are metres in the table frame (x across, y toward the goal, z up, origin at the centre of
the start grid, table surface at z = 0). The defaults are the ones of the project's design; change one
only with a reason written in ``docs/``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The arm's joints, in the order of ``obs["joints"]`` and of an action.
JOINT_NAMES: tuple[str, ...] = ("yaw", "shoulder", "elbow", "wrist_pitch", "wrist_roll")


def check_shift(shift: tuple[float, float] | list[float]) -> tuple[float, float]:
    """A disturbed episode's range of sideways shove lengths ``(lo, hi)`` in metres, checked."""
    lo, hi = (float(v) for v in shift)
    if not 0.0 < lo <= hi <= 0.05:
        raise ValueError(f"disturb_shift must be (lo, hi) with 0 < lo <= hi <= 0.05 m, got {tuple(shift)}")
    return lo, hi


@dataclass(frozen=True)
class ArmGeometry:
    """A 5-joint arm: base yaw, three pitch joints, and a roll joint that keeps the paddle square.

    The last link hangs vertically when ``shoulder + elbow + wrist_pitch = -pi/2``; its end carries a
    square paddle (``paddle_half`` half width, ``paddle_half_height`` half height) that pushes the block.
    """

    base_y: float = -0.28
    shoulder_height: float = 0.10
    upper_arm: float = 0.25
    forearm: float = 0.22
    wrist_link: float = 0.08
    paddle_half: float = 0.012
    paddle_half_height: float = 0.015
    lower: tuple[float, ...] = (-1.2, -0.6, -2.8, -2.8, -1.3)
    upper: tuple[float, ...] = (1.2, 1.7, 0.4, 1.6, 1.3)
    #: Largest change of any joint target in one control step (rad).
    max_step: float = 0.15

    @property
    def n_joints(self) -> int:
        return len(self.lower)


@dataclass(frozen=True)
class TaskGeometry:
    """Geometry of ``compound-push`` (the towel-rolling analogue of Kase et al. 2019, sec. IV)."""

    block_half: float = 0.02
    grid: tuple[float, ...] = (-0.04, -0.02, 0.0, 0.02, 0.04)
    heldout_cells: tuple[float, ...] = (-0.03, -0.01, 0.01, 0.03)
    heldout_random: int = 9
    heldout_margin: float = 0.005
    centre_line_half: float = 0.005
    goal_half_x: float = 0.015
    goal_min_y: float = 0.08
    stroke: float = 0.045
    home_tol: float = 0.05
    #: Tip position (table frame) of the HOME posture: raised and clear of the table area.
    home_tip: tuple[float, float, float] = (0.0, -0.11, 0.12)
    tip_low_z: float = 0.02
    tip_transit_z: float = 0.085
    standoff: float = 0.008
    control_hz: float = 10.0
    physics_dt: float = 0.002
    time_limit: int = 400
    camera_height: float = 0.56
    camera_y: float = 0.03
    camera_fovy: float = 30.0
    disturb_shift: tuple[float, float] = (0.02, 0.04)
    disturb_after: tuple[float, float] = (0.01, 0.02)

    @property
    def substeps(self) -> int:
        return round(1.0 / (self.control_hz * self.physics_dt))

    def on_line(self, x: float) -> bool:
        """Block centre on the centre line (needs no relocation)."""
        return abs(x) <= self.centre_line_half + 1e-9

    def in_goal(self, x: float, y: float) -> bool:
        return abs(x) <= self.goal_half_x and y >= self.goal_min_y

    def grid_positions(self) -> list[tuple[float, float]]:
        """The 25 trained start positions, row by row (y), then across (x)."""
        return [(x, y) for y in self.grid for x in self.grid]

    def heldout_positions(self) -> list[tuple[float, float]]:
        """The 16 cell centres plus ``heldout_random`` fixed random positions off the line.

        Random positions lie inside the grid and keep ``heldout_margin`` from the on-line boundary
        ``|x| = centre_line_half``; they come from a fixed generator so the list never changes.
        """
        cells = [(x, y) for y in self.heldout_cells for x in self.heldout_cells]
        rng = np.random.default_rng(20190403)
        lo, hi = min(self.grid), max(self.grid)
        extra: list[tuple[float, float]] = []
        while len(extra) < self.heldout_random:
            x, y = rng.uniform(lo, hi, size=2)
            if abs(abs(x) - self.centre_line_half) < self.heldout_margin:
                continue
            extra.append((round(float(x), 4), round(float(y), 4)))
        return cells + extra

    def pushes_needed(self, y: float) -> int:
        """Push strokes the expert needs from start row ``y`` to reach the goal (1 to 3 on the grid)."""
        return max(1, math.ceil((self.goal_min_y - y) / self.stroke - 1e-9))


DEFAULT_ARM = ArmGeometry()
DEFAULT_TASK = TaskGeometry()
