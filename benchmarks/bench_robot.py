"""The robot runner's cost per control step: a trained policy on the simulated arm through
``run_robot`` directly and over TCP (``serve-robot`` in another process + ``SocketRobot``), against the
bare loop of the same steps (observe, ``policy.act``, command) in the same run.

Run: ``.venv/bin/python benchmarks/bench_robot.py --policy runs/demo/policy`` (any policy folder).
Prints a table and writes ``benchmarks/results/robot.json``: per way, the median and p95 over interleaved
rounds of the mean time of a step (observe + act + clamp + command, as fast as the robot answers), and the
median and range of its ratio to the same round's bare loop.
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


def _over_tcp(policy, episodes: int) -> float:
    """:func:`_through_runner` against ``serve-robot`` in another process (a fresh server each call)."""
    server = subprocess.Popen(
        [sys.executable, "-m", "visuomotor.cli", "serve-robot", "--port", "0", "--once"],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert server.stderr is not None
    port = int(re.search(r":(\d+)", server.stderr.readline()).group(1))  # type: ignore[union-attr]
    client = SocketRobot(port=port)
    try:
        return _through_runner(client, policy, episodes)
    finally:
        client.close()
        server.wait(timeout=30)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True)
    p.add_argument("--episodes", type=int, default=3, help="episodes per way and round")
    p.add_argument("--rounds", type=int, default=5, help="rounds of the three ways, interleaved")
    args = p.parse_args()
    robot = SimRobot()
    policy = load_policy_folder(args.policy, robot.max_joint_step)
    ways = ("bare loop", "run_robot, direct", "run_robot, over TCP")
    times: dict[str, list[float]] = {k: [] for k in ways}
    for _ in range(args.rounds):  # interleaved, so a slow spell of the machine hits every way alike
        times["bare loop"].append(_bare(robot, policy, args.episodes))
        times["run_robot, direct"].append(_through_runner(robot, policy, args.episodes))
        times["run_robot, over TCP"].append(_over_tcp(policy, args.episodes))
    robot.close()
    base = np.array(times["bare loop"])
    ratios = {k: np.array(v) / base for k, v in times.items()}
    doc = {
        "machine": platform.processor() or platform.machine(),
        "steps_per_episode": STEPS,
        "episodes": args.episodes,
        "rounds": args.rounds,
        "ms_per_step": {k: float(np.median(v)) * 1e3 for k, v in times.items()},
        "ms_per_step_p95": {k: float(np.percentile(v, 95)) * 1e3 for k, v in times.items()},
        "ratio_to_bare": {k: float(np.median(r)) for k, r in ratios.items()},
        "ratio_to_bare_range": {k: [float(r.min()), float(r.max())] for k, r in ratios.items()},
    }
    print(f"{'way':<24}{'median ms / step':>18}{'p95':>8}{'x bare (median)':>17}{'x bare range':>16}")
    for k in ways:
        lo, hi = doc["ratio_to_bare_range"][k]
        print(
            f"{k:<24}{doc['ms_per_step'][k]:>18.2f}{doc['ms_per_step_p95'][k]:>8.2f}"
            f"{doc['ratio_to_bare'][k]:>17.2f}{f'{lo:.2f}-{hi:.2f}':>16}"
        )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "robot.json").write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
