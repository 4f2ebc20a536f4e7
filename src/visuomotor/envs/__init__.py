"""Simulated robots and tasks; ``import visuomotor`` registers them with Gymnasium."""

from visuomotor.envs.compound_push import CONDITIONS, DISTRACTOR_PARTS, CompoundPushEnv, condition_positions
from visuomotor.envs.geometry import DEFAULT_ARM, DEFAULT_TASK, JOINT_NAMES, ArmGeometry, TaskGeometry
from visuomotor.envs.task_graph import COMPOUND_PUSH_GRAPH, TaskGraph, Unit

ENV_ID = "visuomotor/CompoundPush-v0"
#: Task names of the command line and the Gymnasium ids they stand for.
TASKS: dict[str, str] = {"compound-push": ENV_ID}


def register_envs() -> None:
    """Register ``visuomotor/CompoundPush-v0`` (idempotent)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(
            id=ENV_ID,
            entry_point="visuomotor.envs.compound_push:CompoundPushEnv",
            max_episode_steps=DEFAULT_TASK.time_limit,
        )


def make_task_env(task: str = "compound-push", image_size: int = 64):
    """Make the Gymnasium environment of a task (with its time limit) by its command-line name."""
    import gymnasium as gym

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; available: {sorted(TASKS)}")
    register_envs()
    return gym.make(TASKS[task], image_size=image_size)


__all__ = [
    "COMPOUND_PUSH_GRAPH",
    "CONDITIONS",
    "DEFAULT_ARM",
    "DEFAULT_TASK",
    "DISTRACTOR_PARTS",
    "ENV_ID",
    "JOINT_NAMES",
    "TASKS",
    "ArmGeometry",
    "CompoundPushEnv",
    "TaskGeometry",
    "TaskGraph",
    "Unit",
    "condition_positions",
    "make_task_env",
    "register_envs",
]
