"""What the adapters share: the bounds the user gives, the clamp against the last measurement, pacing."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from visuomotor.robot import UnsafeCommandError, clamp_command


class BoundedArm:
    """Limits, step bound and control period of an arm whose own API has none of them; subclasses set
    ``self._last`` (the measured joints, rad) in ``observe``."""

    def __init__(
        self, names: Sequence[str], lower: Sequence[float], upper: Sequence[float], max_joint_step: float, period: float
    ) -> None:
        kind = type(self).__name__
        if not (len(names) == len(lower) == len(upper)) or not names:
            raise ValueError(f"{kind}: joints, lower and upper must be non-empty and of one length")
        self._lower, self._upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
        if not np.all(self._lower < self._upper):
            raise ValueError(f"{kind}: every lower limit must be below its upper limit")
        self._max_step, self._period = float(max_joint_step), float(period)
        self._last: np.ndarray | None = None
        self._sent_at = time.monotonic()

    @property
    def control_period(self) -> float:
        return self._period

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self._lower.copy(), self._upper.copy()

    @property
    def max_joint_step(self) -> float:
        return self._max_step

    def _clamp(self, targets: np.ndarray) -> np.ndarray:
        if self._last is None:
            raise UnsafeCommandError("command() before observe(): the step bound needs measured joints")
        return clamp_command(targets, self._last, self._lower, self._upper, self._max_step)[0]

    def _pace(self) -> None:
        """Return one control period after the previous command: the APIs send at once, a Robot's
        ``command`` takes its period."""
        wait = self._sent_at + self._period - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self._sent_at = time.monotonic()
