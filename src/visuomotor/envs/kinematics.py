"""Analytic inverse kinematics of the built-in arm (yaw + planar 3-link + roll).

The paddle is kept level and square to the table axes: the last link hangs vertically
(``q2 + q3 + q4 = -pi/2``) and the roll joint undoes the base yaw (``q5 = q1``).
"""

from __future__ import annotations

import math

import numpy as np

from visuomotor.envs.geometry import DEFAULT_ARM, ArmGeometry


class IKError(ValueError):
    """A tip target the arm cannot reach."""


def inverse_kinematics(tip: np.ndarray, arm: ArmGeometry = DEFAULT_ARM) -> np.ndarray:
    """Joint angles ``[5]`` that put the paddle centre at ``tip`` (table frame, metres), elbow up."""
    dx = float(tip[0])
    dy = float(tip[1]) - arm.base_y
    q1 = math.atan2(-dx, dy)
    r = math.hypot(dx, dy)
    # The wrist joint sits one wrist link above the paddle centre.
    u = r
    v = float(tip[2]) + arm.wrist_link - arm.shoulder_height
    d2 = u * u + v * v
    c = (d2 - arm.upper_arm**2 - arm.forearm**2) / (2 * arm.upper_arm * arm.forearm)
    if not -1.0 <= c <= 1.0:
        raise IKError(f"tip target {np.round(tip, 4).tolist()} is out of the arm's reach")
    q3 = -math.acos(c)
    q2 = math.atan2(v, u) - math.atan2(arm.forearm * math.sin(q3), arm.upper_arm + arm.forearm * math.cos(q3))
    q4 = -math.pi / 2 - q2 - q3
    q = np.array([q1, q2, q3, q4, q1])
    if np.any(q < np.asarray(arm.lower)) or np.any(q > np.asarray(arm.upper)):
        raise IKError(
            f"tip target {np.round(tip, 4).tolist()} needs joints {np.round(q, 3).tolist()} outside the limits"
        )
    return q


def forward_kinematics(q: np.ndarray, arm: ArmGeometry = DEFAULT_ARM) -> np.ndarray:
    """Paddle centre ``[3]`` (table frame) for joint angles ``q`` ``[5]``."""
    q1, q2, q3, q4 = (float(v) for v in q[:4])
    r = arm.upper_arm * math.cos(q2) + arm.forearm * math.cos(q2 + q3) + arm.wrist_link * math.cos(q2 + q3 + q4)
    z = (
        arm.shoulder_height
        + arm.upper_arm * math.sin(q2)
        + arm.forearm * math.sin(q2 + q3)
        + arm.wrist_link * math.sin(q2 + q3 + q4)
    )
    return np.array([-r * math.sin(q1), arm.base_y + r * math.cos(q1), z])
