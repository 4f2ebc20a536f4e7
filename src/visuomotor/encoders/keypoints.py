"""Feature points as state: presence-based selection and a constant-velocity Kalman filter (docs/methods.md B1).

Selection **(design choice)**: a point is kept when it is consistently present (mean softmax mass near
its expectation >= ``min_presence``), moves (position standard deviation over the training frames >=
``min_motion``: a point fixed on the table carries no state) and moves smoothly (mean squared
frame-to-frame acceleration <= ``max_jitter`` times its positional variance: a point jumping between
objects does not). At most ``max_points`` are kept, the most present first. ``keypoints.json`` records
every point's statistics and the reason it was kept or dropped.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass
class SelectionConfig:
    min_presence: float = 0.5
    min_motion: float = 0.05
    max_jitter: float = 0.5
    max_points: int = 8

    def __post_init__(self) -> None:
        if not 0 <= self.min_presence <= 1:
            raise ValueError(f"SelectionConfig.min_presence must lie in [0, 1], got {self.min_presence}")
        if self.max_points < 1:
            raise ValueError(f"SelectionConfig.max_points must be >= 1, got {self.max_points}")


def select_points(
    points: np.ndarray, presence: np.ndarray, windows: np.ndarray, config: SelectionConfig
) -> dict[str, Any]:
    """Choose feature points from training-set statistics.

    ``points [N, C, 2]`` and ``presence [N, C]`` over N frames; ``windows [M, 3]`` indices of consecutive
    frame triplets (for the acceleration). Returns the ``keypoints.json`` document.
    """
    pres = presence.mean(0)
    std = points.std(0).mean(-1)
    if len(windows):
        p = points[windows]  # [M, 3, C, 2]
        accel = ((p[:, 2] - 2 * p[:, 1] + p[:, 0]) ** 2).sum(-1).mean(0)
    else:
        accel = np.zeros(points.shape[1])
    jitter = accel / np.maximum(2 * std**2, 1e-12)
    rows: list[dict[str, Any]] = []
    for c in range(points.shape[1]):
        if pres[c] < config.min_presence:
            reason = f"presence {pres[c]:.2f} < {config.min_presence}"
        elif std[c] < config.min_motion:
            reason = f"static (std {std[c]:.3f} < {config.min_motion})"
        elif jitter[c] > config.max_jitter:
            reason = f"jittery (acceleration/variance {jitter[c]:.2f} > {config.max_jitter})"
        else:
            reason = "kept"
        rows.append(
            {
                "index": c,
                "presence_mean": float(pres[c]),
                "position_std": float(std[c]),
                "jitter": float(jitter[c]),
                "kept": reason == "kept",
                "reason": reason,
            }
        )
    candidates = sorted((r for r in rows if r["kept"]), key=lambda r: -r["presence_mean"])
    for r in candidates[config.max_points :]:
        r["kept"], r["reason"] = False, f"beyond the {config.max_points} most present points"
    kept = [r["index"] for r in candidates[: config.max_points]]
    if not kept:
        # Never leave the encoder without a point. A still point tells the policy nothing, so keep the most
        # present of the points that move smoothly (all but the presence test passed), and say so; only
        # when none moves, the most present point of all.
        moving = [c for c in range(len(rows)) if std[c] >= config.min_motion and jitter[c] <= config.max_jitter]
        if moving:
            best = max(moving, key=lambda c: pres[c])
            reason = "no point passed the criterion; kept the most present moving point"
        else:
            best = int(np.argmax(pres))
            reason = "no point passed the criterion and none moves smoothly; kept the most present"
        rows[best]["kept"], rows[best]["reason"] = True, reason
        kept = [best]
    return {"criterion": asdict(config), "kept": sorted(kept), "points": rows}


class KalmanFilter:
    """Constant-velocity Kalman filter per feature point and axis (docs/methods.md B1).

    State per point and axis ``[position, velocity]``; ``F = [[1, dt], [0, 1]]``; white-noise acceleration
    ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``; measurement of the position with variance ``r``. A point
    whose presence is below ``min_presence`` is treated as a missing measurement (prediction only).
    """

    def __init__(
        self,
        n_points: int,
        dt: float,
        process_noise: float = 1.0,
        measurement_noise: float = 1e-3,
        min_presence: float = 0.3,
    ) -> None:
        self.n, self.dt = n_points, dt
        self.F = np.array([[1.0, dt], [0.0, 1.0]])
        self.Q = process_noise * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        self.r = measurement_noise
        self.min_presence = min_presence
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None  # [K, 2 axes, 2]
        self.P = np.zeros((self.n, 2, 2, 2))

    def step(self, measurement: np.ndarray, presence: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Filter one frame: ``measurement [K, 2]``, ``presence [K]`` -> positions, velocities ``[K, 2]``."""
        z = np.asarray(measurement, dtype=np.float64).reshape(self.n, 2)
        seen = np.ones(self.n, bool) if presence is None else np.asarray(presence) >= self.min_presence
        if self.x is None:
            self.x = np.zeros((self.n, 2, 2))
            self.x[..., 0] = z
            # A first measurement that is missing starts with a large uncertainty.
            var = np.where(seen, self.r, 1.0)[:, None]
            self.P = np.zeros((self.n, 2, 2, 2))
            self.P[..., 0, 0] = var
            self.P[..., 1, 1] = 1.0
            return self.x[..., 0].copy(), self.x[..., 1].copy()
        x = self.x @ self.F.T  # predict: x' = F x
        P = self.F @ self.P @ self.F.T + self.Q
        s = P[..., 0, 0] + self.r  # innovation variance, H = [1, 0]
        k = P[..., :, 0] / s[..., None]  # Kalman gain [K, 2, 2]
        innov = z - x[..., 0]
        upd = seen[:, None, None]
        x_new = x + k * innov[..., None]
        P_new = P - k[..., :, None] * P[..., None, 0, :]
        self.x = np.where(upd, x_new, x)
        self.P = np.where(upd[..., None], P_new, P)
        return self.x[..., 0].copy(), self.x[..., 1].copy()
