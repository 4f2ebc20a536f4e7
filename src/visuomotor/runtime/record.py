"""``visuomotor record``: teleoperated demonstrations, labelled unit by unit as they are recorded.

Each control step: observe, read the device, act on its events (end a unit, save, discard, quit),
then move: ``target`` as given, or the measured joints plus ``delta x speed x max_joint_step``,
clamped like every command (:func:`~visuomotor.robot.clamp_command`) and sent as the robot's command
space says (:class:`~visuomotor.robot.CommandSpace`: joint targets, or Fetch's displacements). The
operator ends each unit with a key; its name comes from the task graph (the unit leaving the current
state, or the N-th of several). ``save`` writes the demo to the HDF5 file (crash-safe, the units
checked against the graph) once the last unit has been ended; ``discard`` drops it and starts again.
SIGINT / SIGTERM, an error of the robot or the device stop the robot safely (a hold) and keep every demo
already saved.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from visuomotor.data.episodes import Episode, EpisodeWriter
from visuomotor.envs.task_graph import TaskGraph, UnitSegment
from visuomotor.robot import Robot, clamp_command, command_space_of
from visuomotor.runtime.robot_runner import (
    check_observation,
    check_robot,
    prepare_episode,
    robot_episode,
    safe_stop,
    stop_signals,
)
from visuomotor.runtime.teleop import TeleopDevice


@dataclass
class RecordConfig:
    """What ``record`` needs; the task graph file is required (it names the units)."""

    out: str
    task_graph: str
    #: A full device deflection moves a joint by this share of ``max_joint_step`` per step.
    speed: float = 0.5
    #: A demo longer than this many steps is discarded (the operator forgot to save).
    max_steps: int = 2000
    realtime: bool = True
    overwrite: bool = False

    def __post_init__(self) -> None:
        if not 0 < self.speed <= 1:
            raise ValueError(f"RecordConfig.speed must lie in (0, 1], got {self.speed}")
        if self.max_steps < 2:
            raise ValueError(f"RecordConfig.max_steps must be >= 2, got {self.max_steps}")


def resolve_unit(graph: TaskGraph, state: str, event: str) -> str:
    """The unit an ``unit`` / ``unit:N`` / ``unit=NAME`` event ends, leaving ``state``; ``ValueError``
    (shown to the operator) when the graph has no such unit there."""
    options = graph.units_from(state)
    names = [u.name for u in options]
    if event == "unit":
        if len(options) != 1:
            raise ValueError(f"{len(options)} units leave {state} ({', '.join(names)}): press 1-{len(options)}")
        return options[0].name
    if event.startswith("unit:"):
        k = int(event[5:]) if event[5:].isdigit() else 0
        if not 1 <= k <= len(options):
            raise ValueError(f"no unit {event[5:]} leaves {state} ({', '.join(names)})")
        return options[k - 1].name
    name = event[5:]
    if name not in names:
        raise ValueError(f"unit {name!r} does not leave {state} (there: {', '.join(names) or 'none'})")
    return name


class _Demo:
    """The demonstration being recorded: rows, the units ended so far, the current state."""

    def __init__(self, graph: TaskGraph) -> None:
        self.graph = graph
        self.images: list[np.ndarray] = []
        self.joints: list[np.ndarray] = []
        self.commands: list[np.ndarray] = []
        self.units: list[UnitSegment] = []
        self.state, self.unit_start = graph.start_state, 0

    def end_unit(self, name: str) -> None:
        t = len(self.commands)
        if t == self.unit_start:
            raise ValueError("the unit has no steps yet")
        unit = self.graph.unit(name)
        self.units.append(UnitSegment(name, unit.from_state, unit.to_state, self.unit_start, t))
        self.state, self.unit_start = unit.to_state, t

    def episode(self, final: dict[str, np.ndarray], index: int) -> Episode:
        """Rows plus the final observation (the last command repeated); the last unit takes it."""
        if not self.units:
            raise ValueError("no unit ended yet: end one before saving")
        if len(self.commands) > self.unit_start:
            raise ValueError(
                f"steps {self.unit_start}-{len(self.commands) - 1} belong to no unit: end it before saving"
            )
        last = self.units[-1]
        units = [*self.units[:-1], UnitSegment(last.name, last.from_state, last.to_state, last.t_start, last.t_end + 1)]
        options = {"demo": index, "teleoperated": True}
        return robot_episode(self.images, self.joints, self.commands, final, options, index, units)


def record(robot: Robot, device: TeleopDevice, graph: TaskGraph, config: RecordConfig) -> dict[str, Any]:
    """Record demonstrations until the device says ``quit`` (see the module docstring)."""
    robot = check_robot(robot)
    lower, upper = (np.asarray(a, dtype=np.float64) for a in robot.joint_limits)
    period, space = float(robot.control_period), command_space_of(robot)
    bounds = space.step_bounds(len(lower), float(robot.max_joint_step))
    # A full deflection moves an entry by speed x its step bound, or (one a command sets outright, such
    # as a gripper command) by speed x its range.
    reach = np.where(np.isfinite(bounds), bounds, upper - lower)
    writer = EpisodeWriter(
        Path(config.out),
        "robot",
        {},
        1.0 / period,
        task_graph=graph,
        overwrite=config.overwrite,
        attrs={"robot": type(robot).__name__, "teleoperated": True},
    )
    saved, discarded, stopped, message = 0, 0, None, ""
    last_q: np.ndarray | None = None
    try:
        with stop_signals() as caught:
            done = False
            while not done:
                prepare_episode(robot, saved + discarded, prompt=False)
                demo, next_tick = _Demo(graph), time.monotonic()
                while True:
                    if caught:
                        stopped = f"{caught[0]} received"
                        break
                    try:
                        obs = check_observation(robot.observe(), len(lower))
                        last_q = obs["joints"].astype(np.float64)
                        inp = device.read()
                    except Exception as exc:  # the robot or the device failed: stop the robot first
                        stopped = f"{type(exc).__name__}: {exc}"
                        break
                    action = None
                    for event in inp.events:
                        try:
                            if event.startswith("unit"):
                                demo.end_unit(resolve_unit(graph, demo.state, event))
                                message = f"ended {demo.units[-1].name}"
                            elif event == "save":
                                writer.append(demo.episode(obs, saved))
                                saved, message, action = saved + 1, f"saved demo {saved}", "next"
                            elif event == "discard":
                                discarded, message, action = discarded + 1, "discarded", "next"
                            elif event == "quit":
                                action = "quit"
                            else:
                                message = f"unknown event {event!r}"
                        except ValueError as exc:  # shown to the operator; the recording goes on
                            message = str(exc)
                        if action:
                            break
                    if action == "quit":
                        done = True
                        break
                    if action == "next":
                        break
                    if len(demo.commands) >= config.max_steps:
                        discarded, message = discarded + 1, f"discarded: longer than {config.max_steps} steps"
                        break
                    if inp.target is not None:
                        target = inp.target
                    else:
                        delta = np.zeros_like(last_q) if inp.delta is None else np.asarray(inp.delta, np.float64)
                        target = last_q + np.clip(delta, -1, 1) * config.speed * reach
                    try:
                        safe = space.command(clamp_command(target, last_q, lower, upper, bounds)[0], last_q)
                        robot.command(safe)
                    except Exception as exc:
                        stopped = f"{type(exc).__name__}: {exc}"
                        break
                    demo.images.append(obs["image"])
                    demo.joints.append(obs["joints"])
                    demo.commands.append(safe.astype(np.float32))
                    device.show(obs["image"], _status(demo, saved, message))
                    if config.realtime:
                        next_tick += period
                        time.sleep(max(0.0, next_tick - time.monotonic()))
                if stopped:
                    _, error = safe_stop(robot, last_q, observe=True)
                    stopped += f"; {error}" if error else ""
                    break
    finally:
        writer.close()
        device.close()
    return {"out": config.out, "saved": saved, "discarded": discarded, "stopped": stopped}


def _status(demo: _Demo, saved: int, message: str) -> list[str]:
    ways = ", ".join(f"{k}: {u.name}" for k, u in enumerate(demo.graph.units_from(demo.state), 1))
    return [
        f"demo {saved}  step {len(demo.commands)}",
        f"state {demo.state}; next unit {ways or '-'}",
        f"units: {' '.join(u.name for u in demo.units) or '-'}",
        message,
    ]
