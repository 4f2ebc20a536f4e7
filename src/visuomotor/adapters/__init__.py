"""Adapters from other robot APIs to :class:`visuomotor.robot.Robot` (docs/robot.md).

- :mod:`visuomotor.adapters.lerobot`: a LeRobot robot (``get_observation`` / ``send_action``).
- :mod:`visuomotor.adapters.ros2`: a ROS 2 arm (joint states and a camera in, joint positions out)
  through a transport; :class:`~visuomotor.adapters.ros2.RclpyTransport` is the rclpy one.

Neither imports its framework at module level: LeRobot and rclpy are needed only by the user who has them.
"""
