"""Offscreen MuJoCo rendering with shadows and reflections off.

MuJoCo picks its OpenGL backend when ``mujoco`` is first imported; ``import visuomotor`` sets
``MUJOCO_GL=egl`` when no display is present, so import it before ``mujoco`` (or set the variable).
"""

from __future__ import annotations

import os

import mujoco


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A renderer for ``model`` with shadows and reflections disabled (~900 instead of ~33 frames/s on CPU).

    Keep one per process and close it explicitly: a garbage-collected renderer can free the GL context
    of a newer one.
    """
    model.vis.quality.shadowsize = 0
    try:
        renderer = mujoco.Renderer(model, height, width)
    except mujoco.FatalError as exc:
        raise RuntimeError(
            f"MuJoCo could not create an OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {exc}. "
            "Without a display, set MUJOCO_GL=egl before mujoco is imported (importing visuomotor first does it)."
        ) from exc
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    return renderer
