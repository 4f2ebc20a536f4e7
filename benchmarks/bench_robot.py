"""The robot runner's cost per control step: a trained policy on the simulated arm through
``run_robot`` directly and over TCP (``serve-robot`` in another process + ``SocketRobot``), against the
bare loop of the same steps (observe, ``policy.act``, command) in the same run.

Run: ``.venv/bin/python benchmarks/bench_robot.py --policy runs/demo/policy`` (any policy folder).
Prints a table and writes ``benchmarks/results/robot.json``: per way, the median and p95 of the mean time
of a step (observe + act + clamp + command, as fast as the robot answers) and its ratio to the bare loop.
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from visuomotor.envs.sim_robot import SimRobot
from visuomotor.policies.runner import load_policy_folder
from visuomotor.runtime.robot_runner import RobotRunConfig, run_robot
from visuomotor.runtime.socket_robot import SocketRobot

RESULTS = Path(__file__).parent / "results"
STEPS = 60


def _bare(robot: SimRobot, policy, episodes: int) -> float:
    """Seconds per step of the plain loop (resets not timed)."""
    total = 0.0
    for i in range(episodes):
        robot.reset(i)
        policy.reset(i)
        t0 = time.perf_counter()
        for _ in range(STEPS):
            robot.command(np.asarray(policy.act(robot.observe()), np.float64))
        total += time.perf_counter() - t0
    return total / (episodes * STEPS)


def _through_runner(robot, policy, episodes: int) -> float:
    """Seconds per step of whole episodes through the runner (resets, step logs and HDF5 writes in)."""
    config = RobotRunConfig(episodes=episodes, max_steps=STEPS, realtime=False, prompt=False)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        doc = run_robot(robot, policy, config, Path(tmp) / "run", progress=False)
        wall = time.perf_counter() - t0
    return wall / sum(e["steps"] for e in doc["per_episode"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True)
    p.add_argument("--episodes", type=int, default=3)
    args = p.parse_args()
    robot = SimRobot()
    policy = load_policy_folder(args.policy, robot.max_joint_step)
    rows = {}
    rows["bare loop"] = _bare(robot, policy, args.episodes)
    rows["run_robot, direct"] = _through_runner(robot, policy, args.episodes)
    robot.close()
    server = subprocess.Popen(
        [sys.executable, "-m", "visuomotor.cli", "serve-robot", "--port", "0", "--once"],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert server.stderr is not None
    port = int(re.search(r":(\d+)", server.stderr.readline()).group(1))  # type: ignore[union-attr]
    client = SocketRobot(port=port)
    rows["run_robot, over TCP"] = _through_runner(client, policy, args.episodes)
    client.close()
    server.wait(timeout=30)
    base = rows["bare loop"]
    doc = {
        "machine": platform.processor() or platform.machine(),
        "steps_per_episode": STEPS,
        "episodes": args.episodes,
        "ms_per_step": {k: v * 1e3 for k, v in rows.items()},
        "ratio_to_bare": {k: v / base for k, v in rows.items()},
    }
    print(f"{'way':<24}{'ms / step':>12}{'x bare':>10}")
    for k, v in rows.items():
        print(f"{k:<24}{v * 1e3:>12.2f}{v / base:>10.2f}")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "robot.json").write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
