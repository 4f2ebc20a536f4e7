"""A LeRobot robot as a :class:`visuomotor.robot.Robot`.

LeRobot robots return flat dictionaries: ``get_observation() -> {"shoulder_pan.pos": float, ...,
"front": uint8 [H, W, 3]}`` and take ``send_action({"shoulder_pan.pos": float, ...})``, which returns
what was actually sent. Their motor positions are in degrees (or normalised units) and they carry no
joint limits or control period, so the adapter is told them::

    from lerobot.robots.so101_follower import SO101Follower, SO101FollowerConfig
    from visuomotor.adapters.lerobot import LeRobotArm

    def make_robot():
        arm = SO101Follower(SO101FollowerConfig(port="/dev/ttyACM0", id="lab_arm"))
        arm.connect()
        return LeRobotArm(arm, joints=["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex"],
                          camera="front", lower=[-1.9, -1.7, -1.6, -1.7], upper=[1.9, 1.7, 1.6, 1.7],
                          max_joint_step=0.05, control_period=0.1, unit="deg")

then ``visuomotor run --robot my_lab:make_robot --policy DIR --out DIR``. Joints are radians on the
visuomotor side; ``unit="deg"`` converts both ways.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from visuomotor.adapters.base import BoundedArm


class LeRobotArm(BoundedArm):
    """:class:`~visuomotor.robot.Robot` over any object with LeRobot's ``get_observation`` /
    ``send_action`` (and, optionally, ``disconnect``)."""

    def __init__(
        self,
        robot: Any,
        joints: Sequence[str],
        camera: str,
        lower: Sequence[float],
        upper: Sequence[float],
        max_joint_step: float,
        control_period: float,
        unit: str = "deg",
        suffix: str = ".pos",
    ) -> None:
        if unit not in ("deg", "rad"):
            raise ValueError(f"LeRobotArm: unit must be 'deg' or 'rad', got {unit!r}")
        super().__init__(joints, lower, upper, max_joint_step, control_period)
        self.robot, self.camera = robot, camera
        self.keys = [f"{j}{suffix}" for j in joints]
        self._scale = math.pi / 180.0 if unit == "deg" else 1.0  # robot units -> radians

    def observe(self) -> dict[str, np.ndarray]:
        raw = self.robot.get_observation()
        missing = [k for k in [*self.keys, self.camera] if k not in raw]
        if missing:
            raise KeyError(f"the LeRobot observation lacks {missing}; it has {sorted(raw)}")
        joints = np.array([float(raw[k]) for k in self.keys], np.float64) * self._scale
        self._last = joints
        image = np.asarray(raw[self.camera])
        if image.ndim == 3 and image.shape[0] == 3 and image.shape[-1] != 3:  # channels first
            image = image.transpose(1, 2, 0)
        return {"image": np.ascontiguousarray(image, dtype=np.uint8), "joints": joints.astype(np.float32)}

    def command(self, targets: np.ndarray) -> np.ndarray:
        safe = self._clamp(targets)
        sent = self.robot.send_action({k: float(v / self._scale) for k, v in zip(self.keys, safe, strict=True)})
        out = np.array([float(sent.get(k, v / self._scale)) for k, v in zip(self.keys, safe, strict=True)])
        self._pace()
        return out * self._scale

    def close(self) -> None:
        disconnect = getattr(self.robot, "disconnect", None)
        if callable(disconnect):
            disconnect()
