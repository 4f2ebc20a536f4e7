"""visuomotor: learn robot visuomotor skills from camera images and joint angles.

Importing the package sets ``MUJOCO_GL=egl`` when no display is present (a user's own setting wins)
and registers the built-in Gymnasium environments.
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from visuomotor.envs import ENV_ID, register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["ENV_ID", "__version__", "register_envs"]
