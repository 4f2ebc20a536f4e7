"""State vectors of ``visuomotor rl`` (docs/methods.md B2): what the learner sees at each step."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch

from visuomotor.encoders.keypoints import KalmanFilter
from visuomotor.rl.tasks import STATES, GymTask, State


class StateBuilder:
    """Builds ``x_t`` for one state kind; :attr:`layout` names each part's slice.

    ``vision`` encodes the rendered image with ``encoder`` and filters its features pairwise (x, y of a
    point) with a constant-velocity Kalman filter: the state holds the filtered positions and velocities.
    """

    def __init__(self, task: GymTask, kind: State, encoder: Any | None = None) -> None:
        if kind not in STATES:
            raise ValueError(f"unknown state {kind!r}; choose one of {list(STATES)}")
        if kind == "vision" and encoder is None:
            raise ValueError("the vision state needs an encoder")
        self.task, self.kind = task, kind
        self.encoder: Any = cast(Any, encoder)
        n, d = task.spec.arm_joints, task.spec.tip_dims
        parts = [("joints", n), ("joint_velocities", n), ("tip", d), ("tip_velocity", d)]
        if kind == "oracle":
            parts += [("object", 2), ("object_velocity", 2)]
        elif kind == "vision":
            self.n_features = int(self.encoder.feature_dim)
            if self.n_features % 2:
                raise ValueError(f"vision features come in (x, y) pairs; the encoder gives {self.n_features}")
            parts += [("features", self.n_features), ("feature_velocities", self.n_features)]
            self.kalman = KalmanFilter(self.n_features // 2, task.dt)
            torch.set_flush_denormal(True)  # low-temperature softmax maps make slow float32 denormals
        self.layout: dict[str, slice] = {}
        i = 0
        for name, width in parts:
            self.layout[name] = slice(i, i + width)
            i += width
        self.dim = i
        self._prev_tip: np.ndarray | None = None
        self.last_image: np.ndarray | None = None

    def reset(self) -> None:
        self._prev_tip = None
        if self.kind == "vision":
            self.kalman.reset()

    @torch.no_grad()
    def features(self, image: np.ndarray) -> np.ndarray:
        chw = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None]
        # Not clamped: the filter follows a point past the range of the frames the encoder was fitted on.
        return self.encoder.normalised_features(chw)[0].numpy().astype(np.float64)

    def __call__(self) -> np.ndarray:
        """The state now (renders and encodes the camera image for ``vision``)."""
        task = self.task
        if self.kind == "oracle":
            return self._compose(task.proprio(), task.tip(), [task.object_xy(), task.object_velocity()])
        if self.kind == "vision":
            self.last_image = task.render()
        return self.recorded(task.proprio(), task.tip(), self.last_image)

    def recorded(self, proprio: np.ndarray, tip: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
        """The state of one recorded step (joints and velocities, tip, and for ``vision`` the camera
        image), built exactly as a live step is; call :meth:`reset` before each recording."""
        if self.kind == "oracle":
            raise ValueError("the oracle state needs the object's position, which a recording does not hold")
        extra: list[np.ndarray] = []
        if self.kind == "vision":
            if image is None:
                raise ValueError("the vision state needs the camera image")
            pos, vel = self.kalman.step(self.features(image).reshape(-1, 2))
            extra = [pos.reshape(-1), vel.reshape(-1)]
        return self._compose(proprio, tip, extra)

    def _compose(self, proprio: np.ndarray, tip: np.ndarray, extra: list[np.ndarray]) -> np.ndarray:
        tip = np.asarray(tip, dtype=np.float64)
        tip_vel = np.zeros_like(tip) if self._prev_tip is None else (tip - self._prev_tip) / self.task.dt
        self._prev_tip = tip
        return np.concatenate([np.asarray(proprio, dtype=np.float64), tip, tip_vel, *extra])

    def select(self, name: str) -> np.ndarray:
        """Selection matrix ``[width, dim]`` of one part of the state."""
        sl = self.layout[name]
        A = np.zeros((sl.stop - sl.start, self.dim))
        A[np.arange(sl.stop - sl.start), np.arange(sl.start, sl.stop)] = 1.0
        return A
