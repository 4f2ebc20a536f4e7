"""Closed-loop episodes on a task's Gymnasium environment: the robot runner driving the env as a Robot.

Evaluation, the expert's demonstrations and the trajectory comparison all run here, through
:func:`~visuomotor.runtime.robot_runner.run_robot_episode`: the same observation checks, clamp,
command conversion and safe stop as on a real robot. What the simulator knows besides (its states,
``info``, the frames) is kept by :class:`EnvRobot` for the episode's result.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from visuomotor.data.episodes import Episode
from visuomotor.evaluation.results import EpisodeResult
from visuomotor.policies.base import Policy
from visuomotor.robot import CommandSpace, UnsafeCommandError, command_space_of
from visuomotor.runtime.robot_runner import RobotRunConfig, run_robot_episode


class EnvRobot:
    """A task environment behind the robot protocol: ``command`` steps it; ``done()`` (success or the
    time limit) and ``success()`` are the runner's hooks. Its joints are the simulator's own where the
    env reports them (``joints()``), so the runner's clamp bounds a step from where the arm is, as the
    env's own clamp does."""

    def __init__(self, env: gym.Env, obs: dict[str, np.ndarray], info: dict[str, Any], record: bool, frames: bool):
        self.env = env
        self.base: Any = env.unwrapped  # a task environment: the robot protocol and get_state besides gymnasium's API
        self.command_space: CommandSpace = command_space_of(self.base)
        self._joints = getattr(self.base, "joints", None)  # the simulator's own reading, where it has one
        self._obs, self.info = obs, info
        self.terminated = self.truncated = False
        self.record = record
        #: The simulator's state before each command (and, once finished, after the last).
        self.states: list[np.ndarray] = []
        self.env_states: list[str | None] = [info["attractor"]]
        self.frames: list[np.ndarray] | None = [obs["image"]] if frames else None
        #: The paddle's tip after each command, where the task reports it (the strokes are counted from it).
        self.tips: list[np.ndarray] = []
        self.block_y: list[float] = []

    @property
    def control_period(self) -> float:
        return float(self.base.control_period)

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.base.joint_limits

    @property
    def max_joint_step(self) -> float:
        return float(self.base.max_joint_step)

    def observe(self) -> dict[str, np.ndarray]:
        return {**self._obs, "joints": self._joints()} if callable(self._joints) else dict(self._obs)

    def command(self, command: np.ndarray) -> np.ndarray:
        if self.record:
            self.states.append(self.base.get_state())
        self._obs, _, self.terminated, self.truncated, self.info = self.env.step(command)
        self.env_states.append(self.info["attractor"])
        if "tip" in self.info:
            self.tips.append(np.asarray(self.info["tip"], dtype=np.float64))
            self.block_y.append(float(self.info["block_pose"][1]))
        if self.frames is not None:
            self.frames.append(self._obs["image"])
        return command

    def done(self) -> bool:
        return bool(self.terminated or self.truncated)

    def success(self) -> bool:
        return bool(self.info["is_success"])


def rollout(
    env: gym.Env,
    policy: Policy,
    seed: int,
    options: dict[str, Any],
    record: bool = False,
    keep_frames: bool = False,
) -> EpisodeResult:
    """Run one episode until success or the time limit; an unsafe command ends it as a failure (the
    runner's safe stop), any other fault is raised.

    With ``record``, the episode comes back as an :class:`Episode`: row t is the observation before
    command t and the command sent; one last row holds the final observation with the last command
    repeated (a hold).
    """
    obs, info = env.reset(seed=seed, options=options)
    robot = EnvRobot(env, obs, info, record, keep_frames)
    limit = env.spec.max_episode_steps if env.spec is not None and env.spec.max_episode_steps else 100_000
    config = RobotRunConfig(max_steps=int(limit), realtime=False, prompt=False)
    result, recording = run_robot_episode(robot, policy, config, index=int(seed))
    if result.error is not None and not isinstance(result.error, UnsafeCommandError):
        raise result.error
    episode = None
    if record and recording is not None:
        robot.states.append(robot.base.get_state())
        n = recording.num_samples
        episode = Episode(
            images=recording.images,
            joints=recording.joints,
            actions=recording.actions,
            states=np.stack(robot.states[:n]),
            seed=int(seed),
            reset_options=_jsonable(options),
            units=policy.units(n),
        )
    info = robot.info
    return EpisodeResult(
        seed=int(seed),
        position=(float(info["position"][0]), float(info["position"][1])),
        success=bool(result.success),
        steps=result.steps,
        units=policy.units(result.steps + 1) if record else result.units,
        final_info=info,
        latencies=result.latencies,
        episode=episode,
        frames=robot.frames,
        env_states=robot.env_states,
        decoded=result.states if hasattr(policy, "states") else None,
        stopped=result.stopped,
        graph=getattr(robot.base, "task_graph", None),
        tips=np.stack(robot.tips) if robot.tips else None,
        block_y=np.asarray(robot.block_y) if robot.block_y else None,
    )


def _jsonable(options: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in options.items():
        out[k] = [float(x) for x in v] if isinstance(v, (tuple, list, np.ndarray)) else v
    return out
