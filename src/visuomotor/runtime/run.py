"""``visuomotor run``: closed-loop evaluation episodes of a policy on a task condition (the robot
runner driving the task's env, :mod:`visuomotor.runtime.rollout`).

Episode i of ``run --seed S`` uses seed ``S + i`` and the condition's i-th start position (cycling),
so every figure is reproducible and covers all positions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from visuomotor.data.episodes import MAX_SEED
from visuomotor.data.video import annotate, write_video
from visuomotor.envs import (
    CONDITIONS,
    DISTRACTOR_PARTS,
    TASKS,
    condition_positions,
    expert_config,
    make_expert,
    make_task_env,
    task_geometry,
)
from visuomotor.envs.geometry import DEFAULT_TASK
from visuomotor.envs.names import Condition, DistractorPart, Task
from visuomotor.evaluation.results import EpisodeResult, success_summary
from visuomotor.policies.base import Policy
from visuomotor.robot import command_space_of
from visuomotor.runtime.rollout import rollout
from visuomotor.training.checkpoint import atomic_write_json


@dataclass
class RunConfig:
    """What ``run`` evaluates; ``position`` fixes the start for every episode instead of cycling."""

    #: ``expert`` (the task's scripted expert) or a policy checkpoint folder.
    policy: str = "expert"
    #: The task (its Gymnasium environment).
    task: Task = "compound-push"
    #: The condition the episodes are drawn from (docs/task.md).
    condition: Condition = "trained"
    #: Episodes; episode i uses seed + i and the condition's i-th start position (cycling).
    episodes: int = 100
    #: The first episode's seed.
    seed: int = 0
    #: Camera image side (pixels): the policy's encoder must have been trained at it.
    image_size: int = 64
    #: Fix the block's start X,Y (m) for every episode instead of cycling through the condition's.
    position: tuple[float, float] | None = None
    #: Keep only the condition's start positions that need at least this many push strokes (the
    #: composition test: ``--min-pushes 3`` on a policy trained with ``collect --max-pushes 2``).
    min_pushes: int | None = None
    #: ... and at most this many (``demo --quick`` trains and evaluates on the one-stroke top row).
    max_pushes: int | None = None
    #: The distractor condition's parts shown (``object``, ``table`` or ``both``; a diagnostic).
    distractor_parts: DistractorPart = "both"
    #: compound-push: each episode's block starts up to this far (m, uniform in x and y) from its cell's
    #: position, drawn from the episode's seed, so no two episodes repeat (0: the deterministic starts).
    position_jitter: float = 0.0
    #: compound-push: noise (std, rad, clipped at 2 std) on each joint of the arm's HOME start posture.
    joint_noise: float = 0.0
    #: Also run the task's expert from each episode's start (its seed and options) and report the edit
    #: distance of the policy's units, decoded and by the simulator, to the expert's labelled ones.
    expert_reference: bool = False
    #: ``--policy expert`` and ``--expert-reference``: the compound-push expert's stroke time jitter
    #: (lo, hi), as ``collect`` sets it; None: its default.
    push_time_jitter: tuple[float, float] | None = None
    #: ... and its back-off after each stroke (m); None: its default (the standoff).
    back_off: float | None = None

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"RunConfig.task: unknown task {self.task!r}; available: {sorted(TASKS)}")
        if self.push_time_jitter is not None:  # a JSON list read back
            self.push_time_jitter = (float(self.push_time_jitter[0]), float(self.push_time_jitter[1]))
        self.expert_config()  # its checks
        if self.task != "compound-push" and (self.min_pushes or self.max_pushes):
            raise ValueError(f"RunConfig.min_pushes / max_pushes: compound-push's, not {self.task!r}'s")
        if self.condition not in CONDITIONS:
            raise ValueError(f"RunConfig.condition must be one of {list(CONDITIONS)}, got {self.condition!r}")
        if self.distractor_parts not in DISTRACTOR_PARTS:
            raise ValueError(
                f"RunConfig.distractor_parts must be one of {list(DISTRACTOR_PARTS)}, got {self.distractor_parts!r}"
            )
        if (self.position_jitter or self.joint_noise) and self.task != "compound-push":
            raise ValueError(f"RunConfig.position_jitter / joint_noise: compound-push's, not {self.task!r}'s")
        if not (0.0 <= self.position_jitter < float("inf") and 0.0 <= self.joint_noise < float("inf")):
            raise ValueError("RunConfig.position_jitter and joint_noise must be finite and >= 0")
        if self.distractor_parts != "both" and self.condition != "distractor":
            raise ValueError("RunConfig.distractor_parts applies to the distractor condition only")
        if self.episodes < 1:
            raise ValueError(f"RunConfig.episodes must be >= 1, got {self.episodes}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"RunConfig.seed must lie in [0, {MAX_SEED}] (episode i uses seed + i), got {self.seed}")
        if (self.min_pushes is not None or self.max_pushes is not None) and not self.positions():
            raise ValueError(
                f"RunConfig.min_pushes / max_pushes: no {self.condition} start position needs between "
                f"{self.min_pushes} and {self.max_pushes} pushes"
            )

    def positions(self) -> list[tuple[float, float]]:
        """The start positions episodes cycle through."""
        if self.position is not None:
            return [self.position]
        positions = condition_positions(self.condition, task_geometry(self.task))
        if self.min_pushes is not None:
            positions = [p for p in positions if DEFAULT_TASK.pushes_needed(p[1]) >= self.min_pushes]
        if self.max_pushes is not None:
            positions = [p for p in positions if DEFAULT_TASK.pushes_needed(p[1]) <= self.max_pushes]
        return positions

    def expert_config(self) -> Any:
        """The expert's :class:`~visuomotor.envs.expert.ExpertConfig`, or None for its defaults."""
        return expert_config(self.task, self.push_time_jitter, self.back_off, "RunConfig")

    def episode_options(self, i: int) -> dict[str, Any]:
        positions = self.positions()
        x, y = positions[i % len(positions)]
        options: dict[str, Any] = {"condition": self.condition, "position": (float(x), float(y))}
        if self.distractor_parts != "both":
            options["distractor_parts"] = self.distractor_parts
        if self.position_jitter > 0:
            options["position_jitter"] = self.position_jitter
        if self.joint_noise > 0:
            options["joint_noise"] = self.joint_noise
        return options


def load_policy(spec: str, env: Any, task: str = "compound-push", expert: Any = None) -> Policy:
    """``"expert"`` gives the task's scripted expert on ``env`` (its config ``expert``); otherwise ``spec``
    is a checkpoint folder."""
    if spec == "expert":
        return make_expert(task, env.unwrapped, expert)
    from visuomotor.policies.runner import load_policy_folder

    if not Path(spec).is_dir():
        raise FileNotFoundError(f"--policy {spec!r}: no such policy folder (or pass --policy expert)")
    base = env.unwrapped
    space = command_space_of(base)
    joints = int(base.observation_space["joints"].shape[0])
    if space.kind == "joint_position":
        policy = load_policy_folder(spec, base.max_joint_step)
    else:  # the runner turns the predicted state into the robot's command; the policy's own check is per entry
        policy = load_policy_folder(spec, space.step_bounds(joints, 1.0))
    image_size = int(base.observation_space["image"].shape[0])
    policy.check_fits(joints, getattr(base, "task_graph", None), image_size, f"--task {task}")
    return policy


def run_episodes(
    config: RunConfig, video: str | None = None, progress: bool = True, json_path: str | None = None
) -> dict[str, Any]:
    """Run ``config.episodes`` episodes and return the ``run --json`` document.

    With ``json_path`` the document is rewritten (atomically) after every episode, ``"complete": false``
    until the last one, so an interrupted run or a failed video keeps every finished episode's result.
    """
    env = make_task_env(config.task, image_size=config.image_size)
    results: list[EpisodeResult] = []
    try:
        settings = config.expert_config()
        policy = load_policy(config.policy, env, config.task, settings)
        bar = tqdm(range(config.episodes), desc=f"run {config.condition}", unit="ep", disable=not progress)
        expert = make_expert(config.task, env.unwrapped, settings) if config.expert_reference else None
        for i in bar:
            options = config.episode_options(i)
            r = rollout(env, policy, config.seed + i, options, keep_frames=video is not None and i == 0)
            if expert is not None:
                reference = rollout(env, expert, config.seed + i, options)
                r.expert_units = [u.name for u in reference.units]
            results.append(r)
            bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
            if json_path is not None:
                done = len(results) == config.episodes
                atomic_write_json(json_path, {**success_summary(config.condition, results), "complete": done})
    finally:
        env.close()
    if video is not None:
        write_video(video, episode_frames(results[0]))
    return {**success_summary(config.condition, results), "complete": True}


def episode_frames(result: EpisodeResult) -> list:
    """Camera frames of an episode with the step, the unit and the attractor the arm rests in."""
    assert result.frames is not None
    unit_at = ["-"] * len(result.frames)
    for u in result.units:
        for t in range(u.t_start, min(u.t_end, len(unit_at))):
            unit_at[t] = u.name
    frames = []
    for t, (frame, att) in enumerate(zip(result.frames, result.env_states, strict=True)):
        lines = [f"seed {result.seed} t={t}", f"unit: {unit_at[t]}"]
        if result.decoded is not None:
            # The decoded state after command t-1 is the one the network is in at frame t.
            lines.append(f"decoded: {result.decoded[t - 1] if 0 < t <= len(result.decoded) else '-'}")
        lines.append(f"arm: {att or '-'}")
        frames.append(annotate(frame, lines))
    return frames
