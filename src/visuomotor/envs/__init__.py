"""Simulated robots and tasks; ``import visuomotor`` registers them with Gymnasium.

The names below are imported from their modules on first use (PEP 562), so importing the package (and
``visuomotor --help``) loads neither numpy, MuJoCo nor Gymnasium.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from visuomotor.envs.names import (
    CONDITIONS,
    DISTRACTOR_PARTS,
    ENV_ID,
    FETCH_PICK_PLACE_ID,
    FETCH_PUSH_ID,
    FETCH_TIME_LIMIT,
    TASKS,
)

if TYPE_CHECKING:
    from visuomotor.envs.compound_push import CompoundPushEnv, condition_positions
    from visuomotor.envs.geometry import DEFAULT_ARM, DEFAULT_TASK, JOINT_NAMES, ArmGeometry, TaskGeometry
    from visuomotor.envs.task_graph import COMPOUND_PUSH_GRAPH, TaskGraph, Unit

_LAZY = {
    "CompoundPushEnv": "compound_push",
    "condition_positions": "compound_push",
    "DEFAULT_ARM": "geometry",
    "DEFAULT_TASK": "geometry",
    "JOINT_NAMES": "geometry",
    "ArmGeometry": "geometry",
    "TaskGeometry": "geometry",
    "COMPOUND_PUSH_GRAPH": "task_graph",
    "TaskGraph": "task_graph",
    "Unit": "task_graph",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"visuomotor.envs.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'visuomotor.envs' has no attribute {name!r}")


def register_envs() -> None:
    """Register ``visuomotor/CompoundPush-v0``, ``visuomotor/FetchPickAndPlace-v0`` and
    ``visuomotor/FetchPush-v0`` (idempotent)."""
    import gymnasium as gym

    from visuomotor.envs.geometry import DEFAULT_TASK

    if ENV_ID not in gym.registry:
        gym.register(
            id=ENV_ID,
            entry_point="visuomotor.envs.compound_push:CompoundPushEnv",
            max_episode_steps=DEFAULT_TASK.time_limit,
        )
    for env_id, entry in ((FETCH_PICK_PLACE_ID, "FetchPickPlaceEnv"), (FETCH_PUSH_ID, "FetchPushEnv")):
        if env_id not in gym.registry:
            entry_point = f"visuomotor.envs.fetch:{entry}"
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=FETCH_TIME_LIMIT)


def make_task_env(task: str = "compound-push", image_size: int = 64) -> Any:
    """Make the Gymnasium environment of a task (with its time limit) by its command-line name."""
    import gymnasium as gym

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; available: {sorted(TASKS)}")
    register_envs()
    return gym.make(TASKS[task], image_size=image_size)


def make_expert(task: str, env: Any, config: Any = None) -> Any:
    """The scripted demonstrator of ``task`` for its (unwrapped) environment ``env``; ``config``: a
    compound-push :class:`~visuomotor.envs.expert.ExpertConfig` (None: its defaults)."""
    if config is not None and task != "compound-push":
        raise ValueError(f"an expert config is compound-push's; {task!r}'s expert has its own settings")
    if task == "fetch-pick-place":
        from visuomotor.envs.fetch_expert import FetchExpert

        return FetchExpert(env)
    if task == "fetch-push":
        from visuomotor.envs.fetch_expert import FetchPushExpert

        return FetchPushExpert(env)
    from visuomotor.envs.expert import ExpertConfig, ScriptedExpert

    return ScriptedExpert(env, config=config if config is not None else ExpertConfig())


def expert_config(task: str, push_time_jitter: tuple[float, float] | None, back_off: float | None, where: str) -> Any:
    """The compound-push expert's :class:`~visuomotor.envs.expert.ExpertConfig` with these stroke
    settings (None each: its default), or None when both are None; ``where`` names the config in errors."""
    if push_time_jitter is None and back_off is None:
        return None
    if task != "compound-push":
        raise ValueError(f"{where}.push_time_jitter / back_off set the compound-push expert's strokes, not {task!r}'s")
    from visuomotor.envs.expert import ExpertConfig

    jitter = None if push_time_jitter is None else (float(push_time_jitter[0]), float(push_time_jitter[1]))
    return ExpertConfig(push_time_jitter=jitter, back_off=back_off)


def task_geometry(task: str) -> Any:
    """The numbers of ``task`` (start positions, control rate): ``TaskGeometry`` or ``FetchGeometry``."""
    if task in ("fetch-pick-place", "fetch-push"):
        from visuomotor.envs.fetch import FETCH, FETCH_PUSH

        return FETCH if task == "fetch-pick-place" else FETCH_PUSH
    from visuomotor.envs.geometry import DEFAULT_TASK

    return DEFAULT_TASK


__all__ = [
    "COMPOUND_PUSH_GRAPH",
    "CONDITIONS",
    "DEFAULT_ARM",
    "DEFAULT_TASK",
    "DISTRACTOR_PARTS",
    "ENV_ID",
    "FETCH_PICK_PLACE_ID",
    "FETCH_PUSH_ID",
    "JOINT_NAMES",
    "TASKS",
    "ArmGeometry",
    "CompoundPushEnv",
    "TaskGeometry",
    "TaskGraph",
    "Unit",
    "condition_positions",
    "make_expert",
    "make_task_env",
    "register_envs",
    "task_geometry",
]
