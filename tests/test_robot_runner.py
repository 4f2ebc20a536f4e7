"""The runner for any Robot: the simulated arm driven directly and from another process over TCP,
and every safe-stop case (NaN, exception, late observation, SIGTERM, server killed, runner killed)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from visuomotor.data.episodes import EpisodeDataset
from visuomotor.envs import make_task_env
from visuomotor.envs.sim_robot import SimRobot
from visuomotor.policies.runner import load_policy_folder
from visuomotor.runtime.robot_runner import RobotRunConfig, check_robot, load_robot_factory, run_robot
from visuomotor.runtime.rollout import rollout
from visuomotor.runtime.socket_robot import SocketRobot
from visuomotor.runtime.step_log import StepLogWriter, read_step_log

STEPS = 20
FAST = RobotRunConfig(episodes=2, max_steps=STEPS, realtime=False, prompt=False)


def _episodes(path: Path) -> list:
    with EpisodeDataset(path) as ds:
        return [ds.load(i) for i in range(len(ds))]


def _serve(*extra: str) -> tuple[subprocess.Popen, int]:
    """``visuomotor serve-robot`` on a free port in another process; returns it and the port."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "visuomotor.cli", "serve-robot", "--port", "0", *extra],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    line = proc.stderr.readline()
    match = re.search(r"on [\d.]+:(\d+)", line)
    assert match, f"the server did not start: {line!r}"
    return proc, int(match.group(1))


class FaultyPolicy:
    """The real policy, with a fault injected at step ``at`` (NaN, an exception or a signal)."""

    def __init__(self, policy, at: int, fault: str) -> None:
        self.policy, self.at, self.fault, self.t = policy, at, fault, 0

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def reset(self, seed: int) -> None:
        self.t = 0
        self.policy.reset(seed)

    def act(self, obs):
        self.t += 1
        command = self.policy.act(obs)
        if self.t == self.at:
            if self.fault == "nan":
                return np.full_like(command, np.nan)
            if self.fault == "exception":
                raise RuntimeError("the policy's GPU fell off")
            if self.fault == "sigterm":
                os.kill(os.getpid(), signal.SIGTERM)
            if callable(self.fault):
                self.fault()
        return command


class SlowCamera(SimRobot):
    """The simulated arm whose camera stalls once, at step ``at``."""

    def __init__(self, at: int, delay: float) -> None:
        super().__init__()
        self.at, self.delay, self.t = at, delay, 0

    def observe(self):
        self.t += 1
        if self.t == self.at:
            time.sleep(self.delay)
        return super().observe()


def test_the_runner_drives_the_sim_robot_as_rollout_does_and_the_socket_robot_bit_for_bit(small_policy, tmp_path):
    robot = SimRobot(condition="trained", seed=3)
    policy = load_policy_folder(small_policy, robot.max_joint_step)
    try:
        doc = run_robot(robot, policy, FAST, tmp_path / "direct", progress=False)
    finally:
        robot.close()
    assert doc["complete"] and doc["episodes"] == 2 and doc["stopped"] is None
    assert json.loads((tmp_path / "direct" / "results.json").read_text()) == doc
    assert not list((tmp_path / "direct" / "steps").glob("*.steps"))  # each step log went into the HDF5 file
    direct = _episodes(tmp_path / "direct" / "episodes.h5")
    assert [e.num_samples for e in direct] == [STEPS + 1, STEPS + 1]  # max_steps, then the final observation

    # Evaluation on the task is the same runner on the env (rollout): the arm goes through the same states.
    # Not bit for bit: SimRobot reports float32 joints, so the runner clamps from those, while rollout's
    # env reports its float64 ones; a clamped command differs by their rounding (<= 2.4e-7 rad at
    # |q| <= pi) per step; over 20 steps of feedback that stays far below 1e-5 rad, and a rendered pixel
    # moves by a level or two at most.
    env = make_task_env()
    try:
        for i, ep in enumerate(direct):
            r = rollout(env, policy, 3 + i, robot.options(i), record=True)
            assert r.episode is not None
            np.testing.assert_allclose(r.episode.joints[: STEPS + 1], ep.joints, atol=1e-5, rtol=0)
            pixels = np.abs(r.episode.images[: STEPS + 1].astype(int) - ep.images)
            assert pixels.max() <= 8 and pixels.mean() < 0.01
    finally:
        env.close()

    server, port = _serve("--robot-option", "seed=3", "--once")
    try:
        client = SocketRobot(port=port)
        doc = run_robot(client, policy, FAST, tmp_path / "socket", progress=False)
        client.close()
        assert server.wait(timeout=30) == 0
    finally:
        server.kill()
    remote = _episodes(tmp_path / "socket" / "episodes.h5")
    for a, b in zip(direct, remote, strict=True):  # the same process boundary-free bits over TCP
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.images, b.images)
        np.testing.assert_array_equal(a.joints, b.joints)
    assert all(e["latency_ms"]["median"] > 0 for e in doc["per_episode"])


@pytest.mark.parametrize("fault", ["nan", "exception", "sigterm"])
def test_a_fault_in_the_policy_stops_the_robot_holding_its_position(small_policy, tmp_path, fault):
    robot = SimRobot()
    policy = FaultyPolicy(load_policy_folder(small_policy, robot.max_joint_step), at=6, fault=fault)
    try:
        doc = run_robot(robot, policy, FAST, tmp_path, progress=False)
        after = robot.observe()["joints"]
    finally:
        robot.close()
    expected = {"nan": "NaN", "exception": "RuntimeError: the policy's GPU fell off", "sigterm": "SIGTERM received"}
    # 1 of the 2 episodes asked for has its result: not complete, as run --task would say.
    assert expected[fault] in doc["stopped"] and doc["complete"] is False
    assert json.loads((tmp_path / "results.json").read_text())["complete"] is False
    ep = doc["per_episode"][0]
    assert doc["episodes"] == 1 and ep["success"] is False and ep["steps"] == (5 if fault != "sigterm" else 6)
    # The hold commanded the joints measured at the stop: the arm stays there.
    (recorded,) = _episodes(tmp_path / "episodes.h5")
    assert recorded.num_samples == ep["steps"]
    np.testing.assert_allclose(after, ep["held_at"], atol=2e-3)
    moved = np.abs(recorded.joints[-1] - recorded.joints[0]).max()
    assert moved > 10 * 2e-3  # the arm was moving: holding it is a real check
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the runner's handler is gone


def test_a_late_observation_trips_the_watchdog(tmp_path, small_policy):
    robot = SlowCamera(at=4, delay=0.3)
    policy = load_policy_folder(small_policy, robot.max_joint_step)
    try:
        config = RobotRunConfig(episodes=1, max_steps=STEPS, realtime=False, watchdog=0.15, prompt=False)
        doc = run_robot(robot, policy, config, tmp_path, progress=False)
    finally:
        robot.close()
    assert "late (watchdog 0.15 s)" in doc["stopped"] and doc["per_episode"][0]["steps"] == 3


def test_a_killed_server_stops_the_run_safely_and_says_so(small_policy, tmp_path):
    server, port = _serve()
    try:
        client = SocketRobot(port=port, timeout=2.0)
        policy = FaultyPolicy(
            load_policy_folder(small_policy, client.max_joint_step), at=5, fault=lambda: (server.kill(), server.wait())
        )
        doc = run_robot(client, policy, FAST, tmp_path, progress=False)
        client.close()
    finally:
        server.kill()
    ep = doc["per_episode"][0]
    assert "the command failed: RobotConnectionError" in doc["stopped"]
    assert ep["held_at"] is None and "the hold command failed" in doc["stopped"]
    (recorded,) = _episodes(tmp_path / "episodes.h5")
    assert recorded.num_samples == 4  # the steps the robot carried out


def test_a_killed_runner_leaves_every_finished_step_readable(small_policy, tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "visuomotor.cli", "run", "--robot", "visuomotor.envs.sim_robot:SimRobot",
        "--policy", str(small_policy), "--episodes", "3", "--max-steps", "200", "--out", str(out),
        "--no-prompt", "--quiet",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)  # real time: 10 steps per second
    log = out / "steps" / "episode_0.steps"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 5 * 12_300):
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    steps = read_step_log(log)
    assert len(steps.times) >= 5 and np.all(np.diff(steps.times) > 0.05)  # paced by the control period
    assert steps.images.shape[1:] == (64, 64, 3) and np.all(np.isfinite(steps.commands))
    with EpisodeDataset(out / "episodes.h5") as ds:  # whole, with no finished episode yet
        assert len(ds) == 0


def test_the_step_log_drops_a_torn_record_and_refuses_a_corrupt_one(tmp_path):
    path = tmp_path / "e.steps"
    with StepLogWriter(path, (4, 4, 3), 2) as log:
        for t in range(3):
            log.append(np.full((4, 4, 3), t, np.uint8), np.array([t, -t]), np.array([0.5, 0.25]), 0.1 * t, 1e-3, "HOME")
    steps = read_step_log(path)
    assert len(steps.times) == 3 and not steps.torn and steps.states == ["HOME"] * 3
    np.testing.assert_array_equal(steps.images[2], np.full((4, 4, 3), 2))
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # killed while writing the last record
    steps = read_step_log(path)
    assert len(steps.times) == 2 and steps.torn
    raw = bytearray(data)
    raw[data.index(b"\n") + 20] ^= 0xFF  # a changed byte in the first record
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="step 0 is corrupt"):
        read_step_log(path)
    path.write_bytes(b"not a log\n")
    with pytest.raises(ValueError, match="not a visuomotor step log"):
        read_step_log(path)
    wide = tmp_path / "cartesian.steps"  # a command of another width than the joints (Fetch: 4 of 5)
    with StepLogWriter(wide, (4, 4, 3), 5, 4) as log:
        log.append(np.zeros((4, 4, 3), np.uint8), np.arange(5.0), np.array([1.0, 0.0, 0.2, -1.0]), 0.0, 1e-3)
    steps = read_step_log(wide)
    assert steps.joints.tolist() == [[0, 1, 2, 3, 4]] and np.allclose(steps.commands, [[1.0, 0.0, 0.2, -1.0]])


def test_robot_factories_and_the_protocol_are_checked_by_name():
    assert load_robot_factory("visuomotor.envs.sim_robot:SimRobot") is SimRobot
    with pytest.raises(ValueError, match="expected MODULE:FACTORY"):
        load_robot_factory("visuomotor.envs.sim_robot")
    with pytest.raises(ValueError, match=r"cannot import 'no_such_lab\.arm'"):
        load_robot_factory("no_such_lab.arm:make")
    with pytest.raises(ValueError, match="no callable 'Nope'"):
        load_robot_factory("visuomotor.envs.sim_robot:Nope")
    with pytest.raises(TypeError, match="lacks command, control_period"):
        check_robot(type("HalfRobot", (), {"observe": lambda self: None})())


def test_a_robot_with_no_usable_bounds_is_refused_before_it_moves():
    class Broken:
        control_period, max_joint_step = 0.1, 0.05
        joint_limits = (np.zeros(3), np.ones(3))

        def observe(self):
            raise AssertionError("never observed")

        command = observe

    for attr, value, message in [
        ("control_period", 0.0, "control_period must be a positive"),
        ("max_joint_step", float("nan"), "max_joint_step must be a positive"),
        ("joint_limits", (np.ones(3), np.zeros(3)), "lower < upper"),
    ]:
        robot = Broken()
        setattr(robot, attr, value)
        with pytest.raises(ValueError, match=message):
            check_robot(robot)


def test_run_robot_needs_an_out_folder_and_a_real_factory(small_policy, capsys):
    from visuomotor.cli import main

    assert main(["run", "--robot", "visuomotor.envs.sim_robot:SimRobot", "--policy", str(small_policy)]) == 2
    assert "run --robot needs --out DIR" in capsys.readouterr().err
    args = ["run", "--robot", "my_lab.arm:make", "--policy", str(small_policy), "--out", "/tmp/never"]
    assert main(args) == 2
    assert "cannot import 'my_lab.arm'" in capsys.readouterr().err


def test_an_episode_ends_once_the_state_machine_has_settled_back_in_its_start_state():
    from visuomotor.envs.task_graph import COMPOUND_PUSH_GRAPH
    from visuomotor.policies.runner import units_from_states
    from visuomotor.runtime.robot_runner import _decoded_done

    class Decoded:  # the decoded states of a policy's episode, as AttractorPolicy keeps them
        def __init__(self, states):
            self.states = states

        def units(self, total_steps):
            return units_from_states(self.states, COMPOUND_PUSH_GRAPH, "HOME")

    out_and_back = ["HOME"] * 3 + ["undefined"] * 4 + ["READY"] * 2 + ["undefined"] * 3
    for k, done in ((0, False), (4, False), (5, True), (9, True)):
        assert _decoded_done(Decoded(out_and_back + ["HOME"] * k), "HOME", 5) is done, k
    assert not _decoded_done(Decoded(["HOME"] * 20), "HOME", 5)  # still at the start: no unit yet
    with pytest.raises(ValueError, match="settle_steps must be >= 1"):
        RobotRunConfig(settle_steps=0)


class ReachFor:
    """A stand-in policy that predicts the next joints as the measured ones plus ``offset`` (too far on
    purpose), then NaN at step ``nan_at``."""

    def __init__(self, offset, nan_at: int) -> None:
        self.offset, self.nan_at, self.t = np.asarray(offset, dtype=np.float32), nan_at, 0

    def reset(self, seed: int) -> None:
        self.t = 0

    def act(self, obs):
        self.t += 1
        return np.full(5, np.nan, np.float32) if self.t == self.nan_at else obs["joints"] + self.offset

    def units(self, total_steps: int) -> list:
        return []


def test_a_cartesian_robot_gets_clamped_displacements_and_a_zero_displacement_hold(tmp_path):
    """A robot whose ``command_space`` is Cartesian (the simulated Fetch): the predicted next joints are
    clamped per entry (5 cm a step for the grip site) and sent as Fetch's displacement command; the
    safe stop holds with no displacement; the episode file holds the 4-wide commands as sent."""
    from visuomotor.envs.sim_robot import FetchSimRobot

    robot = FetchSimRobot("fetch-push", position=(0.0, -0.10))
    config = RobotRunConfig(episodes=1, max_steps=10, realtime=False, prompt=False)
    sent: list[np.ndarray] = []
    command = robot.command
    robot.command = lambda c: sent.append(np.asarray(c, dtype=np.float64)) or command(c)  # type: ignore[method-assign]
    doc = run_robot(robot, ReachFor([0.2, 0.0, 0.01, 0.0, 0.5], nan_at=4), config, tmp_path / "out", progress=False)
    robot.close()
    assert "NaN" in doc["stopped"] and doc["per_episode"][0]["steps"] == 3
    # 20 cm of x asked, 5 cm allowed: a full +1; 1 cm of z: 0.2; the finger command as predicted.
    for c, fingers in zip(sent[:3], (-0.5, 0.0, 0.5), strict=True):  # the last finger command + 0.5
        np.testing.assert_allclose(c, [1.0, 0.0, 0.2, fingers], atol=1e-6)
    assert len(sent) == 4 and np.array_equal(sent[3][:3], np.zeros(3))  # the hold: no displacement
    (episode,) = _episodes(tmp_path / "out" / "episodes.h5")
    # float32 commands: the file holds exactly what was sent
    assert episode.actions.shape == (3, 4) and np.array_equal(episode.actions, np.stack(sent[:3]))

    # The same robot served over TCP: its command space travels with it, and the run is the same.
    server, port = _serve(
        "--robot", "visuomotor.envs.sim_robot:FetchSimRobot", "--robot-option", "task=fetch-push",
        "--robot-option", "position=[0.0,-0.10]", "--once",
    )  # fmt: skip
    client = SocketRobot(port=port)
    assert client.command_space == robot.command_space
    remote = run_robot(client, ReachFor([0.2, 0.0, 0.01, 0.0, 0.5], nan_at=4), config, tmp_path / "tcp", progress=False)
    client.close()
    assert server.wait(timeout=30) == 0 and remote["per_episode"][0]["steps"] == 3
    (over_tcp,) = _episodes(tmp_path / "tcp" / "episodes.h5")
    assert np.array_equal(over_tcp.actions, episode.actions) and np.array_equal(over_tcp.joints, episode.joints)


@pytest.mark.parametrize("fault", ["unsafe", "error", "interrupt"])
def test_evaluation_is_the_runner_on_the_env_an_unsafe_command_a_failure_any_other_fault_raised(fault):
    """``rollout`` drives the env through the robot runner: an unsafe command is the runner's safe stop
    (the arm held where it was measured, the episode a failure); a bug in the policy or Ctrl-C is not
    an outcome of the episode, so it reaches the caller."""
    from visuomotor.envs.expert import ScriptedExpert
    from visuomotor.robot import UnsafeCommandError

    env = make_task_env()
    expert = ScriptedExpert(env.unwrapped)
    raised = {
        "unsafe": UnsafeCommandError("asked for a jump"),
        "error": ZeroDivisionError(),
        "interrupt": KeyboardInterrupt(),
    }

    class FaultAtStep3:
        def reset(self, seed):
            self.t = 0
            expert.reset(seed)

        def act(self, obs):
            self.t += 1
            if self.t == 3:
                self.at = env.unwrapped.joints().copy()
                raise raised[fault]
            return expert.act(obs)

        def units(self, total_steps):
            return expert.units(total_steps)

    policy = FaultAtStep3()
    try:
        policy.predicts = "commands"  # a misspelt declaration is refused, not read as the default
        with pytest.raises(ValueError, match="predicts must be 'state' or 'command'"):
            rollout(env, policy, 0, {"condition": "trained", "position": (0.0, 0.0)})
        del policy.predicts
        if fault != "unsafe":
            with pytest.raises(type(raised[fault])):
                rollout(env, policy, 0, {"condition": "trained", "position": (0.0, 0.0)})
            return
        r = rollout(env, policy, 0, {"condition": "trained", "position": (0.0, 0.0)}, record=True)
        assert not r.success and r.steps == 2 and "asked for a jump" in r.stopped
        assert r.episode is not None and r.episode.num_samples == 2  # the two commands sent, no final row
        np.testing.assert_allclose(env.unwrapped.joints(), policy.at, atol=2e-3)  # held, not moved on
    finally:
        env.close()


def test_a_prompt_without_a_terminal_is_refused_before_the_robot_moves(tmp_path, small_policy, monkeypatch):
    """A robot with no ``reset`` hook makes the run prompt the operator; with standard input not a
    terminal (a script, a service) that is a clear error naming ``--no-prompt``, and nothing moved."""
    import io

    class NoResetHook:
        def __init__(self) -> None:
            self.inner = SimRobot(seed=0)
            self.commands = 0

        def __getattr__(self, name):  # everything the Robot protocol needs, except reset
            if name == "reset":
                raise AttributeError(name)
            return getattr(self.inner, name)

        def command(self, command):
            self.commands += 1
            return self.inner.command(command)

    robot = NoResetHook()
    policy = load_policy_folder(small_policy, robot.max_joint_step)
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))
    config = RobotRunConfig(episodes=1, max_steps=STEPS, realtime=False, prompt=True)
    try:
        with pytest.raises(ValueError, match="--no-prompt"):
            run_robot(robot, policy, config, tmp_path / "out", progress=False)
    finally:
        robot.inner.close()
    assert robot.commands == 0 and not (tmp_path / "out").exists()
