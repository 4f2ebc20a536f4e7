"""The outcome of closed-loop episodes and their summary (the ``run --json`` document)."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from visuomotor.data.episodes import Episode
from visuomotor.envs.task_graph import TaskGraph, UnitSegment
from visuomotor.evaluation.stats import wilson_interval


@dataclass
class EpisodeResult:
    """Outcome of one closed-loop episode (``episode`` holds the recording when asked for)."""

    seed: int
    position: tuple[float, float]
    success: bool
    steps: int
    units: list[UnitSegment]
    final_info: dict[str, Any]
    latencies: list[float] = field(default_factory=list)
    episode: Episode | None = None
    frames: list[np.ndarray] | None = None
    #: The env's ``info["attractor"]`` before each command and after the last: the states the robot was in.
    env_states: list[str | None] = field(default_factory=list)
    decoded: list[str] | None = None
    #: The task graph (``env.unwrapped.task_graph``): names the units ``env_states`` pass through.
    graph: TaskGraph | None = None
    stopped: str | None = None
    #: The paddle's tip ``[steps, 3]`` after each command (compound-push), for the strokes.
    tips: np.ndarray | None = None
    #: The block's y ``[steps]`` after each command (compound-push): a stroke moves it.
    block_y: np.ndarray | None = None
    #: The units the task's expert labelled from the same start (``run --expert-reference``).
    expert_units: list[str] | None = None

    @functools.cached_property
    def strokes(self) -> list[tuple[int, int]] | None:
        """The paddle's strokes (:func:`~visuomotor.evaluation.state_machine.strokes`), where tips were kept."""
        from visuomotor.envs.geometry import DEFAULT_TASK
        from visuomotor.evaluation.state_machine import strokes

        return None if self.tips is None else strokes(self.tips, DEFAULT_TASK.tip_low_z, self.block_y)

    @functools.cached_property
    def state_machine(self) -> dict[str, Any]:
        """The episode's state-machine figures (once, for its row and the run's summary): strokes; with a
        decoded state per step, the strokes with ``READY`` decoded between them and the share of steps
        decoded ``undefined``; with the expert's units, the edit distances to them."""
        from visuomotor.evaluation.state_machine import ready_between
        from visuomotor.policies.runner import UNDEFINED

        doc: dict[str, Any] = {}
        if self.strokes is not None:
            doc["strokes"] = len(self.strokes)
        if self.expert_units is not None:
            from visuomotor.evaluation.state_machine import edit_distance

            doc["expert_units"] = list(self.expert_units)
            doc["edit_distance"] = {"units": edit_distance([u.name for u in self.units], self.expert_units)}
            if self.graph is not None and self.env_states:
                doc["edit_distance"]["env_units"] = edit_distance(self.env_units, self.expert_units)
        if self.decoded:
            if self.strokes is not None:
                between = ready_between(self.strokes, self.decoded)
                doc["ready_between_strokes"] = [sum(between), len(between)]
            doc["undefined_share"] = round(sum(s == UNDEFINED for s in self.decoded) / len(self.decoded), 4)
        return doc

    def summary(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "seed": self.seed,
            "position": [round(float(v), 5) for v in self.position],
            "success": self.success,
            "units": [u.name for u in self.units],
            "steps": self.steps,
        }
        if self.graph is not None and self.env_states:
            doc["env_units"] = self.env_units
        # Where the episode ended: the block's centre and the paddle's tip (metres, table frame), and
        # whether the block was in the goal, so a failure tells an unfinished push from a missed return.
        if "block_pose" in self.final_info:
            doc["final_block_xy"] = [round(float(v), 4) for v in self.final_info["block_pose"][:2]]
        if "tip" in self.final_info:
            doc["final_tip"] = [round(float(v), 4) for v in self.final_info["tip"]]
        if "in_goal" in self.final_info:
            doc["final_in_goal"] = bool(self.final_info["in_goal"])
        if "grasps" in self.final_info:  # pick-and-place: grasps made, lost and made again after a loss
            doc["grasps"] = dict(self.final_info["grasps"])
        if self.decoded is not None:
            from visuomotor.policies.runner import collapse_states

            doc["states"] = collapse_states(self.decoded)
            if self.latencies:
                lat = np.asarray(self.latencies) * 1e3
                doc["latency_ms"] = {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95))}
        if self.stopped:
            doc["stopped"] = self.stopped
        doc.update(self.state_machine)
        return doc

    @functools.cached_property
    def env_units(self) -> list[str]:
        """The units the robot went through by the simulator's account of its states (not the policy's
        decoding): a recovery loop taken in closed loop shows here (``regrasp``, ``realign``)."""
        from visuomotor.policies.runner import UNDEFINED, units_from_states

        assert self.graph is not None
        states = [UNDEFINED if s is None else s for s in self.env_states]
        return [u.name for u in units_from_states(states[1:], self.graph, states[0])]


def _distinct(results: list[EpisodeResult]) -> tuple[int, int]:
    """Episodes that differ from one another, and how many of them succeeded: a repeat of a deterministic
    start (the same position, steps, outcome and final block pose) adds no information, so it counts once."""
    keys = set()
    for r in results:
        pose = r.final_info.get("block_pose")
        end = None if pose is None else tuple(np.round(np.asarray(pose, dtype=np.float64), 9).tolist())
        keys.add((r.position, r.success, r.steps, end))
    return len(keys), sum(key[1] for key in keys)


def state_machine_summary(results: list[EpisodeResult]) -> dict[str, Any]:
    """Over the episodes: strokes per episode (mean, and their distribution), the share of consecutive
    strokes with ``READY`` decoded between them, and the share of steps decoded ``undefined``."""
    rows = [r.state_machine for r in results]
    doc: dict[str, Any] = {}
    counts = [row["strokes"] for row in rows if "strokes" in row]
    if counts:
        doc["strokes_per_episode"] = float(np.mean(counts))
        doc["strokes_histogram"] = {str(k): int(v) for k, v in zip(*np.unique(counts, return_counts=True), strict=True)}
    pairs = [row["ready_between_strokes"] for row in rows if "ready_between_strokes" in row]
    if pairs:
        total = sum(p[1] for p in pairs)
        doc["ready_between_strokes_share"] = (sum(p[0] for p in pairs) / total) if total else None
    distances = [row["edit_distance"] for row in rows if "edit_distance" in row]
    if distances:
        doc["edit_distance"] = {k: float(np.mean([d[k] for d in distances if k in d])) for k in distances[0]}
    steps = [(r.decoded, row["undefined_share"]) for r, row in zip(results, rows, strict=True) if r.decoded]
    if steps:
        doc["undefined_share"] = float(sum(len(d) * share for d, share in steps) / sum(len(d) for d, _ in steps))
    return doc


def success_summary(condition: str, results: list[EpisodeResult]) -> dict[str, Any]:
    """The ``run --json`` document: rate, 95% Wilson interval and one row per episode; where episodes
    repeat one another, also how many are distinct and the Wilson interval over those."""
    n = len(results)
    k = sum(r.success for r in results)
    lo, hi = wilson_interval(k, n)
    doc: dict[str, Any] = {
        "condition": condition,
        "episodes": n,
        "success_rate": k / n if n else 0.0,
        "success_ci95": [lo, hi],
        "per_episode": [r.summary() for r in results],
    }
    n_distinct, k_distinct = _distinct(results)
    if n_distinct < n:
        doc["distinct_episodes"] = n_distinct
        doc["success_ci95_distinct"] = list(wilson_interval(k_distinct, n_distinct))
    if results and results[0].graph is not None:
        # Per unit: the episodes that went through it (by the env's states) and how many of them succeeded.
        taken: dict[str, dict[str, int]] = {}
        for r in results:
            for name in set(r.env_units):
                row = taken.setdefault(name, {"episodes": 0, "succeeded": 0})
                row["episodes"] += 1
                row["succeeded"] += int(r.success)
        doc["units_taken"] = dict(sorted(taken.items()))
    if results and "grasps" in results[0].final_info:
        # The regrasp loop by the simulator's grasp events: episodes that lost a grasp, regrasped, succeeded.
        lost = [r for r in results if r.final_info["grasps"]["lost"] > 0]
        doc["regrasp"] = {
            "episodes_with_a_lost_grasp": len(lost),
            "regrasped": sum(r.final_info["grasps"]["regrasped"] > 0 for r in lost),
            "succeeded": sum(r.success for r in lost),
        }
    machine = state_machine_summary(results)
    if machine:
        doc["state_machine"] = machine
    if results and results[0].decoded is not None and any(r.latencies for r in results):
        lat = np.concatenate([r.latencies for r in results]) * 1e3
        doc["control_latency_ms"] = {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95))}
    return doc
