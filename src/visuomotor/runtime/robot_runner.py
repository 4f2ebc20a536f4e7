"""Drive any :class:`~visuomotor.robot.Robot` with a policy, in real time, stopping it safely.

The runner uses the protocol only (``observe``, ``command``, ``control_period``, ``joint_limits``,
``max_joint_step``) and four optional hooks: ``reset(episode)`` (prepare the next episode; without it
the operator is asked to), ``success()`` (whether the task was done), ``done()`` (whether the episode
is over: a simulated task's end) and ``stop()`` (after the safe stop).

Every step: observe (late past ``watchdog`` seconds: safe stop), check the observation's shapes and
values, one policy step, :func:`~visuomotor.robot.clamp_command` against the measured joints, command,
then wait for the next tick of ``control_period``. A **safe stop** commands the last measured joints
once (a hold), calls ``stop()`` when the robot has it, and commands nothing more; it follows a NaN or
unsafe command, an exception in the policy or the robot, a late observation, SIGINT / SIGTERM.

An episode ends when the robot's ``done()`` says so, or, for a robot without it, when the policy's
decoded state machine is back in its start state after at least one unit and has stayed there
``settle_steps`` steps; or after ``max_steps``. Each step goes to a live step
log as it happens (:mod:`visuomotor.runtime.step_log`); a finished episode goes to ``OUT/episodes.h5`` (the crash-safe
episode writer) and ``OUT/results.json`` is rewritten after each.
"""

from __future__ import annotations

import importlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from visuomotor.data.episodes import Episode, EpisodeWriter
from visuomotor.envs.task_graph import TaskGraph, UnitSegment
from visuomotor.policies.base import Policy
from visuomotor.robot import Robot, UnsafeCommandError, clamp_command, command_space_of
from visuomotor.runtime.step_log import StepLogWriter
from visuomotor.training.checkpoint import atomic_write_json


@dataclass
class RobotRunConfig:
    """How ``run --robot`` drives a robot; saved in ``OUT/results.json``."""

    episodes: int = 1
    #: An episode that has not come back to the start state by then ends here.
    max_steps: int = 300
    #: Steps the decoded state must stay in the start state before the episode ends: the hidden state
    #: reaches its attractor a step or two before the arm settles on the posture.
    settle_steps: int = 5
    #: Wait for each tick of the robot's control period (off: as fast as the robot answers, for a
    #: simulated robot).
    realtime: bool = True
    #: An observation that takes longer than this (seconds) stops the robot.
    watchdog: float = 1.0
    #: Ask the operator to reset the scene between episodes when the robot has no ``reset`` hook.
    prompt: bool = True

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"RobotRunConfig.episodes must be >= 1, got {self.episodes}")
        if self.max_steps < 1:
            raise ValueError(f"RobotRunConfig.max_steps must be >= 1, got {self.max_steps}")
        if self.settle_steps < 1:
            raise ValueError(f"RobotRunConfig.settle_steps must be >= 1, got {self.settle_steps}")
        if not 0 < self.watchdog < float("inf"):
            raise ValueError(f"RobotRunConfig.watchdog must be a positive number of seconds, got {self.watchdog}")


class LateObservationError(RuntimeError):
    """The robot's observation came later than the watchdog allows."""


@dataclass
class RobotEpisode:
    """One episode on a robot: its steps, decoded states and units, timing and why it stopped."""

    index: int
    steps: int
    units: list[UnitSegment]
    states: list[str]
    latencies: list[float] = field(default_factory=list)
    overruns: int = 0
    stopped: str | None = None
    success: bool | None = None
    #: The joints the safe stop held (``None``: not stopped, or the hold could not be sent).
    held_at: list[float] | None = None
    #: What stopped it (``None``: not stopped, or stopped by a signal), for a caller that re-raises.
    error: BaseException | None = field(default=None, repr=False)

    def summary(self) -> dict[str, Any]:
        from visuomotor.policies.runner import collapse_states

        lat = np.asarray(self.latencies) * 1e3
        doc: dict[str, Any] = {
            "episode": self.index,
            "steps": self.steps,
            "units": [u.name for u in self.units],
            "states": collapse_states(self.states),
            "latency_ms": {
                "median": float(np.median(lat)),
                "p95": float(np.percentile(lat, 95)),
                "max": float(lat.max()),
            }
            if len(lat)
            else None,
            "overruns": self.overruns,
            "success": self.success,
        }
        if self.stopped:
            doc["stopped"] = self.stopped
            doc["held_at"] = self.held_at
        return doc


def load_robot_factory(spec: str) -> Callable[[], Robot]:
    """``"package.module:factory"`` -> the callable (imported from the user's module on ``sys.path``)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"--robot {spec!r}: expected MODULE:FACTORY, e.g. my_lab.arm:make_robot")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"--robot {spec!r}: cannot import {module_name!r} ({exc}); is it on PYTHONPATH?") from exc
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ValueError(f"--robot {spec!r}: {module_name} has no callable {attr!r}")
    return factory


def check_robot(robot: object) -> Robot:
    """``robot`` if it implements the protocol with sane values, else a ``TypeError`` / ``ValueError``
    naming what it lacks or what is wrong (no runner starts on a robot it cannot bound)."""
    names = ("observe", "command", "control_period", "joint_limits", "max_joint_step")
    missing = [n for n in names if not hasattr(robot, n)]
    if missing:
        raise TypeError(f"{type(robot).__name__} is not a Robot: it lacks {', '.join(missing)} (visuomotor.robot)")
    r: Robot = robot  # type: ignore[assignment]
    period, step = float(r.control_period), float(r.max_joint_step)
    lower, upper = (np.asarray(a, dtype=np.float64) for a in r.joint_limits)
    if not 0 < period < float("inf"):
        raise ValueError(f"{type(robot).__name__}.control_period must be a positive number of seconds, got {period}")
    if not 0 < step < float("inf"):
        raise ValueError(f"{type(robot).__name__}.max_joint_step must be a positive number, got {step}")
    if lower.ndim != 1 or lower.shape != upper.shape or not np.all(lower < upper):
        raise ValueError(f"{type(robot).__name__}.joint_limits must be two [J] arrays with lower < upper")
    command_space_of(robot)  # a declared command space must be one
    return r


def check_observation(obs: object, joints: int | None) -> dict[str, np.ndarray]:
    """The observation if well formed (``image`` uint8 ``[H, W, 3]``, finite ``joints [J]``), else
    :class:`UnsafeCommandError` saying what is wrong: a policy must never act on a broken reading."""
    if not isinstance(obs, dict) or "image" not in obs or "joints" not in obs:
        raise UnsafeCommandError("the observation must be a dict with 'image' and 'joints'")
    image, q = np.asarray(obs["image"]), np.asarray(obs["joints"], dtype=np.float32)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise UnsafeCommandError(f"the observed image must be uint8 [H, W, 3], got {image.dtype} {image.shape}")
    if q.ndim != 1 or (joints is not None and q.shape[0] != joints):
        raise UnsafeCommandError(f"the observed joints have shape {q.shape}, the robot has {joints} joints")
    if not np.all(np.isfinite(q)):
        raise UnsafeCommandError(f"the observed joints contain NaN or inf: {q.tolist()}")
    return {**obs, "image": image, "joints": q}


@contextmanager
def stop_signals() -> Iterator[list[str]]:
    """Within the block SIGINT and SIGTERM set a flag (the list receives the signal's name) instead of
    killing the process, so the loop can stop the robot safely first (main thread only)."""
    caught: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return

    def handler(signum: int, _frame: object) -> None:
        caught.append(signal.Signals(signum).name)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield caught
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def safe_stop(robot: Robot, last_joints: np.ndarray | None, observe: bool) -> tuple[np.ndarray | None, str | None]:
    """Hold the measured joints once, then ``stop()`` if the robot has it; nothing after.

    With ``observe`` the joints are measured afresh (the arm may have moved since the last step);
    otherwise, or when that reading fails, the last good measurement is held. Returns the joints held
    (``None`` when no hold could be sent) and the error that prevented the hold or ``stop()``, if any.
    """
    held, error = None, None
    hold = last_joints
    if observe:
        try:
            hold = check_observation(robot.observe(), None)["joints"].astype(np.float64)
        except Exception:  # the last good measurement is the best left
            hold = last_joints
    if hold is not None and np.all(np.isfinite(hold)):
        try:
            robot.command(command_space_of(robot).hold(np.asarray(hold, dtype=np.float64)))
            held = np.asarray(hold, dtype=np.float64)
        except Exception as exc:  # the robot is unreachable: nothing more can be sent
            error = f"the hold command failed: {type(exc).__name__}: {exc}"
    stop = getattr(robot, "stop", None)
    if callable(stop):
        try:
            stop()
        except Exception as exc:
            error = (error + "; " if error else "") + f"stop() failed: {type(exc).__name__}: {exc}"
    return held, error


def _decoded_done(policy: Policy, start: str | None, settle: int) -> bool:
    """Back in the start state after at least one unit, and there for the last ``settle`` steps."""
    states = getattr(policy, "states", None)
    if start is None or not states or len(states) < settle or any(s != start for s in states[-settle:]):
        return False
    return len(policy.units(len(states))) >= 1


def run_robot_episode(
    robot: Robot,
    policy: Policy,
    config: RobotRunConfig,
    index: int = 0,
    log_path: str | Path | None = None,
    signals: list[str] | None = None,
) -> tuple[RobotEpisode, Episode | None]:
    """One episode (see the module docstring); returns it and its recording (``None`` when stopped
    before the first observation)."""
    lower, upper = (np.asarray(a, dtype=np.float64) for a in robot.joint_limits)
    period, space = float(robot.control_period), command_space_of(robot)
    bounds = space.step_bounds(len(lower), float(robot.max_joint_step))
    start = getattr(policy, "start", None)
    predicts = getattr(policy, "predicts", "state")
    if predicts not in ("state", "command"):
        raise ValueError(f"{type(policy).__name__}.predicts must be 'state' or 'command', got {predicts!r}")
    gives_commands = predicts == "command"
    robot_done = getattr(robot, "done", None)
    policy.reset(index)
    images: list[np.ndarray] = []
    joints: list[np.ndarray] = []
    commands: list[np.ndarray] = []
    latencies: list[float] = []
    overruns = 0
    stopped: str | None = None
    error: BaseException | None = None
    fresh = True  # whether the robot still answers, so the safe stop can measure the joints again
    last_q: np.ndarray | None = None
    log: StepLogWriter | None = None
    t_episode = time.monotonic()
    next_tick = t_episode
    try:
        for _step in range(config.max_steps):
            if signals:
                stopped = f"{signals[0]} received"
                break
            t0 = time.monotonic()
            try:
                raw = robot.observe()
                waited = time.monotonic() - t0
                if waited > config.watchdog:
                    raise LateObservationError(
                        f"the observation came {waited:.3f} s late (watchdog {config.watchdog} s)"
                    )
                obs = check_observation(raw, len(lower))
                last_q = np.asarray(raw["joints"], dtype=np.float64)  # at the robot's precision, for the clamp
                t1 = time.monotonic()
                target = np.asarray(policy.act(obs), dtype=np.float64)
                if gives_commands:
                    target = space.target(target, last_q)
                # The policy predicts the next joints; the robot takes them as its command space says.
                safe = space.command(clamp_command(target, last_q, lower, upper, bounds)[0], last_q)
                latencies.append(time.monotonic() - t1)
            except (UnsafeCommandError, LateObservationError) as exc:
                stopped, fresh, error = str(exc), not isinstance(exc, LateObservationError), exc
                break
            except Exception as exc:  # the policy or the robot failed: stop the robot before anything else
                stopped, error = f"{type(exc).__name__}: {exc}", exc
                break
            if log is None and log_path is not None:
                log = StepLogWriter(log_path, obs["image"].shape, len(lower), len(safe))
            if log is not None:
                log.append(obs["image"], obs["joints"], safe, t1 - t_episode, latencies[-1], _last_state(policy))
            images.append(obs["image"])
            joints.append(obs["joints"])
            commands.append(safe.astype(np.float32))
            try:
                robot.command(safe)
            except Exception as exc:  # not known to have moved: its row is not recorded
                stopped, fresh, error = f"the command failed: {type(exc).__name__}: {exc}", False, exc
                images.pop(), joints.pop(), commands.pop()
                break
            # A robot that knows when its task is over (a simulated one) ends the episode; else the policy.
            if robot_done() if callable(robot_done) else _decoded_done(policy, start, config.settle_steps):
                break
            next_tick += period
            now = time.monotonic()
            if config.realtime:
                if now > next_tick:
                    overruns += 1
                    next_tick = now  # late: start the next period now instead of bunching steps
                else:
                    time.sleep(next_tick - now)
    except KeyboardInterrupt as exc:  # outside stop_signals (a thread, or a caller's own handler)
        stopped, error = "KeyboardInterrupt", exc
    held: np.ndarray | None = None
    if stopped is not None:
        held, hold_error = safe_stop(robot, last_q, observe=fresh)
        if hold_error:
            stopped += f"; {hold_error}"
    if log is not None:
        log.close()
    states = list(getattr(policy, "states", []))
    units = policy.units(len(commands))
    success = None
    hook = getattr(robot, "success", None)
    if callable(hook) and stopped is None:
        success = bool(hook())
    episode_result = RobotEpisode(
        index,
        len(commands),
        units,
        states,
        latencies,
        overruns,
        stopped,
        success if stopped is None else False,
        None if held is None else [float(v) for v in held],
        error,
    )
    episode = _recording(images, joints, commands, robot, stopped, index) if images else None
    return episode_result, episode


def _last_state(policy: Policy) -> str:
    states = getattr(policy, "states", None)
    return str(states[-1]) if states else ""


def robot_episode(
    images: list[np.ndarray],
    joints: list[np.ndarray],
    commands: list[np.ndarray],
    final: dict[str, np.ndarray] | None,
    reset_options: dict[str, Any],
    seed: int,
    units: list[UnitSegment] | None = None,
) -> Episode:
    """Steps of a robot in the HDF5 layout: row t = the observation before command t, plus (given
    ``final``) one last row with the final observation and the last command repeated (a hold); no
    simulator state (width 0)."""
    if final is not None:
        images, joints, commands = [*images, final["image"]], [*joints, final["joints"]], [*commands, commands[-1]]
    return Episode(
        images=np.stack(images),
        joints=np.stack(joints).astype(np.float32),
        actions=np.stack(commands).astype(np.float32),
        states=np.zeros((len(images), 0)),
        seed=seed,
        reset_options=reset_options,
        units=units,
    )


def _recording(
    images: list[np.ndarray],
    joints: list[np.ndarray],
    commands: list[np.ndarray],
    robot: Robot,
    stopped: str | None,
    index: int,
) -> Episode:
    """The episode with its final observation when it can still be read (not after a stop)."""
    final = None
    if stopped is None:
        try:
            final = check_observation(robot.observe(), len(joints[0]))
        except Exception:  # the episode is still recorded, without the final observation
            final = None
    options = {"episode": index, **({"stopped": stopped} if stopped else {})}
    return robot_episode(images, joints, commands, final, options, index)


def asks_operator(robot: Robot, prompt: bool) -> bool:
    """Whether each episode starts with the operator asked to reset the scene: ``prompt`` is on and the
    robot has no ``reset(index)`` hook of its own."""
    return prompt and not callable(getattr(robot, "reset", None))


def prepare_episode(robot: Robot, index: int, prompt: bool) -> None:
    """Call the robot's ``reset(index)`` hook, or ask the operator to reset the scene (:func:`asks_operator`)."""
    if asks_operator(robot, prompt):
        input(f"episode {index}: reset the scene, then press Enter ")
        return
    hook = getattr(robot, "reset", None)
    if callable(hook):
        hook(index)


def run_robot(
    robot: Robot,
    policy: Policy,
    config: RobotRunConfig,
    out: str | Path,
    graph: TaskGraph | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``config.episodes`` episodes; write ``OUT/episodes.h5``, ``OUT/results.json`` (rewritten after
    each episode, ``"complete": false`` until every episode asked for has its result) and live step logs
    ``OUT/steps/episode_<i>.steps``
    (removed once the episode is in the HDF5 file). Stops at the first safe stop."""
    robot = check_robot(robot)
    if asks_operator(robot, config.prompt) and not sys.stdin.isatty():
        # Before the robot moves: a prompt nobody can answer would end the run in an EOFError.
        raise ValueError(
            f"{type(robot).__name__} has no reset(episode) hook, so the run asks the operator to reset the scene "
            "before each episode, but standard input is not a terminal; pass --no-prompt (RobotRunConfig.prompt=False) "
            "to run without asking"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "results.json").exists() or (out / "episodes.h5").exists():
        raise FileExistsError(f"{out} holds a finished run (results.json / episodes.h5); choose another --out")
    episodes: list[RobotEpisode] = []
    writer = EpisodeWriter(
        out / "episodes.h5",
        "robot",
        {},
        1.0 / float(robot.control_period),
        task_graph=None,
        attrs={"robot": type(robot).__name__},
    )
    try:
        with stop_signals() as caught:
            for i in range(config.episodes):
                prepare_episode(robot, i, config.prompt)
                log_path = out / "steps" / f"episode_{i}.steps"
                result, recording = run_robot_episode(robot, policy, config, i, log_path, caught)
                if recording is not None:
                    writer.append(recording)
                    log_path.unlink(missing_ok=True)
                episodes.append(result)
                atomic_write_json(out / "results.json", _results(config, episodes))
                if progress:
                    print(_line(result), file=sys.stderr)
                if result.stopped:
                    break
    finally:
        writer.close()
    doc = _results(config, episodes)
    atomic_write_json(out / "results.json", doc)
    return doc


def _line(r: RobotEpisode) -> str:
    units = " ".join(u.name for u in r.units) or "-"
    tail = f", stopped: {r.stopped}" if r.stopped else ""
    return f"episode {r.index}: {r.steps} steps, units {units}, success {r.success}{tail}"


def _results(config: RobotRunConfig, episodes: list[RobotEpisode]) -> dict[str, Any]:
    """The ``results.json`` document; ``complete``: every episode asked for has its result (as in
    ``run --task``), so a run a safe stop or a signal cut short says ``false``."""
    lat = np.concatenate([e.latencies for e in episodes]) * 1e3 if any(e.latencies for e in episodes) else np.zeros(0)
    known = [e.success for e in episodes if e.success is not None]
    return {
        "config": asdict(config),
        "episodes": len(episodes),
        "success_rate": (sum(known) / len(known)) if known else None,
        "stopped": next((e.stopped for e in episodes if e.stopped), None),
        "control_latency_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95))}
        if len(lat)
        else None,
        "overruns": sum(e.overruns for e in episodes),
        "per_episode": [e.summary() for e in episodes],
        "complete": len(episodes) == config.episodes,
    }
