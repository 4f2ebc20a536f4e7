"""A ROS 2 arm as a :class:`visuomotor.robot.Robot`, through a transport.

:class:`Ros2Arm` holds the logic (joint names in the robot's order, stale messages, image encodings,
the clamp, pacing); a transport moves the messages. :class:`RclpyTransport` is the ROS 2 one: it
subscribes to ``sensor_msgs/JointState`` and ``sensor_msgs/Image`` and publishes
``std_msgs/Float64MultiArray`` joint positions (the input of ros2_control's
``forward_position_controller``). rclpy comes with a ROS 2 installation (``source
/opt/ros/<distro>/setup.bash``), not from PyPI, so it is imported only when that transport is made::

    def make_robot():
        transport = RclpyTransport(joint_topic="/joint_states", image_topic="/camera/image_raw",
                                   command_topic="/forward_position_controller/commands")
        return Ros2Arm(transport, joints=["j1", "j2", "j3", "j4", "j5"], lower=[...], upper=[...],
                       max_joint_step=0.05, control_period=0.1)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from visuomotor.adapters.base import BoundedArm


@dataclass
class JointState:
    """A ``sensor_msgs/JointState`` as the adapter needs it: names, positions and its time (s)."""

    names: list[str]
    positions: list[float]
    stamp: float


@dataclass
class ImageMessage:
    """A ``sensor_msgs/Image``: ``height``, ``width``, ``encoding`` (``rgb8``/``bgr8``), ``step``, bytes."""

    height: int
    width: int
    encoding: str
    step: int
    data: bytes
    stamp: float


class Transport(Protocol):
    """What :class:`Ros2Arm` needs from ROS: the latest messages, a publisher and the clock."""

    def latest_joint_state(self) -> JointState | None: ...

    def latest_image(self) -> ImageMessage | None: ...

    def publish_positions(self, positions: list[float]) -> None: ...

    def now(self) -> float: ...


def decode_image(msg: ImageMessage) -> np.ndarray:
    """``uint8 [H, W, 3]`` RGB of an ``rgb8`` or ``bgr8`` image (rows may be padded to ``step``)."""
    if msg.encoding not in ("rgb8", "bgr8"):
        raise ValueError(f"image encoding {msg.encoding!r}: rgb8 or bgr8 expected")
    rows = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)
    image = rows[:, : msg.width * 3].reshape(msg.height, msg.width, 3)
    return np.ascontiguousarray(image[..., ::-1] if msg.encoding == "bgr8" else image)


class Ros2Arm(BoundedArm):
    """:class:`~visuomotor.robot.Robot` over a :class:`Transport`; observations older than
    ``max_age`` seconds (or missing) raise, so the runner stops the arm."""

    def __init__(
        self,
        transport: Transport,
        joints: Sequence[str],
        lower: Sequence[float],
        upper: Sequence[float],
        max_joint_step: float,
        control_period: float,
        max_age: float = 0.5,
    ) -> None:
        super().__init__(joints, lower, upper, max_joint_step, control_period)
        self.transport, self.joints, self.max_age = transport, list(joints), float(max_age)

    def observe(self) -> dict[str, np.ndarray]:
        state, image = self.transport.latest_joint_state(), self.transport.latest_image()
        now = self.transport.now()
        if state is None or image is None:
            raise RuntimeError("no joint state or image received yet")
        for what, stamp in (("joint state", state.stamp), ("image", image.stamp)):
            if now - stamp > self.max_age:
                raise RuntimeError(f"the latest {what} is {now - stamp:.3f} s old (max_age {self.max_age} s)")
        index = {n: i for i, n in enumerate(state.names)}
        missing = [j for j in self.joints if j not in index]
        if missing:
            raise KeyError(f"the joint state lacks {missing}; it has {state.names}")
        q = np.array([state.positions[index[j]] for j in self.joints], np.float64)
        self._last = q
        return {"image": decode_image(image), "joints": q.astype(np.float32)}

    def command(self, targets: np.ndarray) -> np.ndarray:
        safe = self._clamp(targets)
        self.transport.publish_positions([float(v) for v in safe])
        self._pace()
        return safe


class RclpyTransport:  # pragma: no cover  (needs a ROS 2 installation)
    """The rclpy transport: one node, spun in a background thread."""

    def __init__(
        self, joint_topic: str, image_topic: str, command_topic: str, node_name: str = "visuomotor_runner"
    ) -> None:
        import threading

        import rclpy
        from rclpy.node import Node
        from sensor_msgs.msg import Image
        from sensor_msgs.msg import JointState as JointStateMsg
        from std_msgs.msg import Float64MultiArray

        if not rclpy.ok():
            rclpy.init()
        self._msg_type = Float64MultiArray
        self.node: Any = Node(node_name)
        self._state: JointState | None = None
        self._image: ImageMessage | None = None
        self.node.create_subscription(JointStateMsg, joint_topic, self._on_state, 10)
        self.node.create_subscription(Image, image_topic, self._on_image, 1)
        self._pub = self.node.create_publisher(Float64MultiArray, command_topic, 10)
        self._thread = threading.Thread(target=rclpy.spin, args=(self.node,), daemon=True)
        self._thread.start()

    def _stamp(self, msg: Any) -> float:
        return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)

    def _on_state(self, msg: Any) -> None:
        self._state = JointState(list(msg.name), list(msg.position), self._stamp(msg))

    def _on_image(self, msg: Any) -> None:
        self._image = ImageMessage(msg.height, msg.width, msg.encoding, msg.step, bytes(msg.data), self._stamp(msg))

    def latest_joint_state(self) -> JointState | None:
        return self._state

    def latest_image(self) -> ImageMessage | None:
        return self._image

    def publish_positions(self, positions: list[float]) -> None:
        self._pub.publish(self._msg_type(data=positions))

    def now(self) -> float:
        return float(self.node.get_clock().now().nanoseconds) * 1e-9
