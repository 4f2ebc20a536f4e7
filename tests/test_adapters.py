"""The LeRobot and ROS 2 adapters, each in front of the simulated arm (LeRobot's dictionaries in degrees;
ROS 2 messages through a transport whose joint order, image encoding and clock are ROS's)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visuomotor.adapters.lerobot import LeRobotArm
from visuomotor.adapters.ros2 import ImageMessage, JointState, Ros2Arm, decode_image
from visuomotor.envs.sim_robot import SimRobot
from visuomotor.policies.runner import load_policy_folder
from visuomotor.runtime.robot_runner import RobotRunConfig, run_robot

NAMES = ["base", "shoulder", "elbow", "wrist", "paddle"]
CONFIG = RobotRunConfig(episodes=1, max_steps=12, realtime=False, prompt=False)


class SimAsLeRobot:
    """The simulated arm behind LeRobot's API: flat dict observations in degrees, ``send_action``."""

    def __init__(self) -> None:
        self.sim, self.sent = SimRobot(), []

    def get_observation(self):
        obs = self.sim.observe()
        return {
            **{f"{n}.pos": math.degrees(float(q)) for n, q in zip(NAMES, obs["joints"], strict=True)},
            "front": obs["image"],
        }

    def send_action(self, action):
        self.sent.append(action)
        sent = self.sim.command(np.radians([action[f"{n}.pos"] for n in NAMES]))
        return {f"{n}.pos": math.degrees(float(q)) for n, q in zip(NAMES, sent, strict=True)}

    def disconnect(self) -> None:
        self.sim.close()


class SimOverRos:
    """A ROS-like transport in front of the simulated arm: joint states in another order than the
    arm's, images as padded ``bgr8`` rows, stamps from a clock the test can stop."""

    def __init__(self) -> None:
        self.sim, self.clock, self.frozen_at = SimRobot(), 100.0, None

    def now(self) -> float:
        self.clock += 0.1
        return self.clock

    def _stamp(self) -> float:
        return self.frozen_at if self.frozen_at is not None else self.clock

    def latest_joint_state(self):
        q = self.sim.observe()["joints"]
        order = [3, 0, 4, 1, 2]
        return JointState([NAMES[i] for i in order], [float(q[i]) for i in order], self._stamp())

    def latest_image(self):
        rgb = self.sim.observe()["image"]
        h, w, _ = rgb.shape
        rows = np.zeros((h, w * 3 + 4), np.uint8)  # rows padded to a 4-byte multiple beyond the pixels
        rows[:, : w * 3] = rgb[..., ::-1].reshape(h, w * 3)
        return ImageMessage(h, w, "bgr8", w * 3 + 4, rows.tobytes(), self._stamp())

    def publish_positions(self, positions):
        self.sim.command(np.asarray(positions))


def test_a_lerobot_robot_runs_a_policy_in_radians_and_gets_degrees(small_policy, tmp_path):
    device = SimAsLeRobot()
    lower, upper = device.sim.joint_limits
    arm = LeRobotArm(device, NAMES, "front", lower, upper, device.sim.max_joint_step, 1e-3, unit="deg")
    obs = arm.observe()
    np.testing.assert_allclose(obs["joints"], device.sim.observe()["joints"], atol=1e-6)
    np.testing.assert_array_equal(obs["image"], device.sim.observe()["image"])
    policy = load_policy_folder(small_policy, arm.max_joint_step)
    try:
        doc = run_robot(arm, policy, CONFIG, tmp_path, progress=False)
    finally:
        arm.close()
    assert doc["stopped"] is None and doc["per_episode"][0]["steps"] == 12
    assert len(device.sent) == 12 and set(device.sent[0]) == {f"{n}.pos" for n in NAMES}
    # The adapter clamps in radians before converting: no sent step exceeds the bound (in degrees).
    sent = np.array([[a[f"{n}.pos"] for n in NAMES] for a in device.sent])
    assert np.abs(np.diff(sent, axis=0)).max() <= math.degrees(arm.max_joint_step) + 1e-6
    with pytest.raises(KeyError, match="lacks"):
        LeRobotArm(device, ["nope"], "front", [0], [1], 0.1, 0.1).observe()


def test_a_ros2_arm_reorders_joints_decodes_bgr8_and_stops_on_stale_messages(small_policy, tmp_path):
    transport = SimOverRos()
    lower, upper = transport.sim.joint_limits
    arm = Ros2Arm(transport, NAMES, lower, upper, transport.sim.max_joint_step, 1e-3, max_age=0.5)
    obs = arm.observe()
    np.testing.assert_array_equal(obs["joints"], transport.sim.observe()["joints"])  # the arm's order again
    np.testing.assert_array_equal(obs["image"], transport.sim.observe()["image"])  # padding and BGR undone
    policy = load_policy_folder(small_policy, arm.max_joint_step)
    doc = run_robot(arm, policy, CONFIG, tmp_path / "live", progress=False)
    assert doc["stopped"] is None and doc["per_episode"][0]["steps"] == 12

    transport.frozen_at = transport.clock  # the driver stops publishing: every message ages
    doc = run_robot(arm, policy, CONFIG, tmp_path / "stale", progress=False)
    assert "s old (max_age 0.5 s)" in doc["stopped"] and doc["per_episode"][0]["steps"] < 12
    transport.sim.close()
    with pytest.raises(ValueError, match="rgb8 or bgr8"):
        decode_image(ImageMessage(1, 1, "mono8", 1, b"\0", 0.0))
