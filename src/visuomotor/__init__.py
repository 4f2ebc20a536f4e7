"""visuomotor: learn robot visuomotor skills from camera images and joint angles.

Importing the package sets ``MUJOCO_GL=egl`` when no display is present (a user's own setting wins)
and registers the built-in Gymnasium environments: at once when Gymnasium is already imported,
otherwise right after it is (so ``import visuomotor`` itself stays light and ``visuomotor --help``
answers at once).
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
from types import ModuleType

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from visuomotor.envs import ENV_ID, register_envs

__version__ = "0.1.0"


class _ThenRegister(importlib.abc.Loader):
    """Gymnasium's own loader, then :func:`register_envs` once the module is complete."""

    def __init__(self, loader: importlib.abc.Loader) -> None:
        self.loader = loader

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self.loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self.loader.exec_module(module)
        register_envs()

    def __getattr__(self, name: str) -> object:  # everything else is the original loader's
        return getattr(self.loader, name)


class _RegisterAfterGymnasium(importlib.abc.MetaPathFinder):
    """Registers the environments when ``gymnasium`` is first imported, then steps aside."""

    def find_spec(self, name: str, path: object = None, target: object = None) -> importlib.machinery.ModuleSpec | None:
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.loader is not None:
            spec.loader = _ThenRegister(spec.loader)
        return spec


if "gymnasium" in sys.modules:
    register_envs()
elif not any(isinstance(f, _RegisterAfterGymnasium) for f in sys.meta_path):
    sys.meta_path.insert(0, _RegisterAfterGymnasium())

__all__ = ["ENV_ID", "__version__", "register_envs"]
