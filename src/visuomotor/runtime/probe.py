"""Does vision choose the next unit? And do closed-loop hidden states sit at their attractors?

**The vision probe** (docs/policy.md, "Vision chooses the next unit"). A scene is a state of the task at a
boundary between two of the expert's units: the arm at rest in an attractor state (``HOME``, ``READY``,
``AT_BLOCK``) and the block where that expert episode left it, so the scene itself shows which unit comes
next (at ``READY``: the block short of the goal -> ``push``, in the goal -> ``finish``, shoved off the line
-> ``recover``; at ``HOME``: on the line -> ``approach``, off it -> ``approach_relocate``). The policy's
hidden state is set to that state's attractor — the state every unit arriving there is trained to end in,
so it carries nothing of the scene — and the policy runs closed loop from the scene until the arm reaches
another state's pose (at rest or passing through: a policy trained without the demonstrator's rests flows
from unit to unit). The unit it started is the task graph's unit between the two states, named by the
simulator (decoder-independent); from ``READY``, ``push`` once a stroke moved the block
(:mod:`~visuomotor.evaluation.state_machine`); ``READY`` counts only with the block within the expert's
1 cm of the centre line; ``stays`` when the arm never leaves its state's pose, ``none`` when it reaches
no other state in the horizon. The confusion table per attractor counts, for each unit the scene calls
for, the units the policy started.

**Closed-loop attractor figures.** Over closed-loop episodes, at every step where the simulator says the
arm rests in a state q, the hidden state's distance to q's attractor (in E: where the constraint ties it)
against its distance to the other attractors (not in E): the per-unit figure of ``analyze`` measured on
the states the policy actually visits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from visuomotor.envs import CONDITIONS, condition_positions, make_expert
from visuomotor.envs.expert import ExpertConfig
from visuomotor.envs.task_graph import TaskGraph
from visuomotor.evaluation.state_machine import strokes
from visuomotor.policies.runner import AttractorPolicy
from visuomotor.robot import UnsafeCommandError
from visuomotor.runtime.rollout import rollout
from visuomotor.training.loop import one_torch_thread

#: READY is behind a block this close to the centre line (m): the expert's own limit, beyond which a block
#: at READY needs ``recover``.
READY_BLOCK_X = ExpertConfig().off_line
#: Steps a probe trial may take to reach the next attractor state (about twice the expert's longest unit).
PROBE_HORIZON = 100


@dataclass
class Scene:
    """A boundary of an expert episode: reset with ``seed`` / ``options``, then ``state``."""

    seed: int
    options: dict[str, Any]
    state: np.ndarray
    at: str
    expected: str


def branch_scenes(env: gym.Env, per_condition: int = 10, seed: int = 20_000, expert_config: Any = None) -> list[Scene]:
    """The unit boundaries of expert episodes (``per_condition`` starts of each condition, on and off the
    centre line in turn; seeds from ``seed``, off the evaluated ones') where the arm rests in the unit's
    start state; the expert with ``expert_config`` (None: its defaults), that of the policy's demos."""
    base: Any = env.unwrapped  # the task env: set_state, observe, attractor
    expert = make_expert("compound-push", base, expert_config)
    scenes: list[Scene] = []
    k = 0
    for condition in CONDITIONS:
        positions = condition_positions(condition)
        on = [p for p in positions if base.task.on_line(p[0])]
        off = [p for p in positions if not base.task.on_line(p[0])]
        for i in range(per_condition):
            pool = on if (i % 2 == 0 and on) or not off else off
            options = {"condition": condition, "position": pool[(5 * (i // 2)) % len(pool)]}
            episode_seed, k = seed + k, k + 1
            r = rollout(env, expert, episode_seed, options, record=True)
            if not r.success or r.episode is None or r.episode.units is None:
                continue
            # The scene is replayed without the shove (it already happened, or it would happen again).
            replay = {**options, "condition": "trained" if condition == "disturbed" else condition}
            for unit in r.episode.units:
                state = r.episode.states[unit.t_start]
                env.reset(seed=episode_seed, options=replay)
                base.set_state(state)
                if base.attractor() == unit.from_state:
                    scenes.append(Scene(episode_seed, replay, state, unit.from_state, unit.name))
    return scenes


def probe_unit(policy: AttractorPolicy, env: gym.Env, scene: Scene, graph: TaskGraph) -> str:
    """The unit the policy starts from ``scene`` with its hidden state at the scene's attractor: the
    first state whose pose the arm reaches after leaving the scene's (at rest or passing through; ``READY``
    only with the block on the centre line), or ``push`` once a stroke has moved the block."""
    base: Any = env.unwrapped
    env.reset(seed=scene.seed, options=scene.options)
    base.set_state(scene.state)
    obs = base.observe()
    policy.reset(scene.seed)
    policy.set_state(scene.at)
    tips: list[np.ndarray] = []
    block_y: list[float] = []
    left = False  # the arm has left the scene's pose
    for _ in range(PROBE_HORIZON):
        try:
            action = policy.act(obs)
        except UnsafeCommandError:
            return "stopped"
        obs, _, terminated, truncated, _info = env.step(action)
        pose = base.attractor(at_rest=False)
        if pose == "READY" and abs(float(base.block_pose()[0])) > READY_BLOCK_X:
            pose = None  # behind an off-line block: not READY, which is behind the block on the line
        tips.append(base.tip())
        block_y.append(float(base.block_pose()[1]))
        if scene.at == "READY" and strokes(np.stack(tips), base.task.tip_low_z, np.asarray(block_y)):
            return "push"
        left = left or pose != scene.at
        if pose is not None and pose != scene.at:
            return graph.unit_between(scene.at, pose)
        if terminated or truncated:
            break
    return "stays" if not left else "none"


def vision_probe(policy: AttractorPolicy, env: gym.Env, scenes: list[Scene]) -> dict[str, Any]:
    """The confusion table per attractor: ``{state: {expected unit: {started unit: count}}}``, and the
    share of trials per attractor whose started unit is the one the scene calls for."""
    graph = policy.graph
    table: dict[str, dict[str, dict[str, int]]] = {}
    for scene in scenes:
        started = probe_unit(policy, env, scene, graph)
        row = table.setdefault(scene.at, {}).setdefault(scene.expected, {})
        row[started] = row.get(started, 0) + 1
    follows = {}
    for state, rows in table.items():
        total = sum(sum(r.values()) for r in rows.values())
        right = sum(r.get(expected, 0) for expected, r in rows.items())
        follows[state] = {"trials": total, "follows_scene": right / total if total else None}
    return {"confusion": table, "per_attractor": follows, "horizon": PROBE_HORIZON}


@torch.no_grad()
def closed_loop_attractors(
    policy: AttractorPolicy, env: gym.Env, episodes: int = 10, seed: int = 0
) -> tuple[dict[str, Any], np.ndarray, list[str]]:
    """Over ``episodes`` trained-condition episodes: at every step the simulator has the arm at rest in a
    state q, the hidden state's mean distance to q's attractor (in E) and to the others (not in E).
    Returns the figures, and those hidden states ``[N, 2H]`` with their states (for a plot)."""
    attractors = policy.decoder.attractors
    names = list(policy.decoder.names)
    positions = condition_positions("trained")
    in_e: list[float] = []
    not_e: list[float] = []
    per_state: dict[str, list[float]] = {}
    hidden_at: list[np.ndarray] = []
    labels: list[str] = []
    for i in range(episodes):
        r = rollout(env, policy, seed + i, {"condition": "trained", "position": positions[i % len(positions)]})
        for h, q in zip(policy.hidden, r.env_states, strict=False):  # hidden[t]: after seeing observation t
            if q is None or q not in names:
                continue
            d = np.linalg.norm(attractors - h[None], axis=1)
            own = names.index(q)
            in_e.append(float(d[own]))
            not_e.extend(float(v) for j, v in enumerate(d) if j != own)
            per_state.setdefault(q, []).append(float(d[own]))
            hidden_at.append(h)
            labels.append(q)
    mean_in = float(np.mean(in_e)) if in_e else float("nan")
    mean_not = float(np.mean(not_e)) if not_e else float("nan")
    doc = {
        "episodes": episodes,
        "steps_at_rest": len(in_e),
        "in_E": mean_in,
        "not_in_E": mean_not,
        "ratio": mean_in / mean_not if not_e and mean_not > 0 else float("nan"),
        "per_state": {q: {"steps": len(v), "mean_distance": float(np.mean(v))} for q, v in sorted(per_state.items())},
        "threshold": float(policy.decoder.threshold),
    }
    return doc, np.asarray(hidden_at), labels


def _closed_loop_figures(
    policy: AttractorPolicy, env: gym.Env, probe_starts: int, episodes: int, expert: Any
) -> dict[str, Any]:
    doc: dict[str, Any] = {}
    if probe_starts > 0:
        doc["vision_probe"] = vision_probe(policy, env, branch_scenes(env, probe_starts, expert_config=expert))
    if episodes > 0:
        doc["closed_loop_attractors"], points, labels = closed_loop_attractors(policy, env, episodes)
        doc["_points"] = (points, labels)
    return doc


def closed_loop_analysis(
    policy_dir: str,
    out: str,
    probe_starts: int = 10,
    episodes: int = 10,
    image_size: int = 64,
    expert: Any = None,
) -> dict[str, Any]:
    """The vision probe (``probe_starts`` episodes per condition of the expert with config ``expert``
    make its scenes) and the closed-loop attractor figures (``episodes`` episodes) of a compound-push
    policy; written to ``OUT/closed_loop.json`` and ``OUT/pca_closed_loop.png``."""
    from pathlib import Path

    from visuomotor.envs import make_task_env
    from visuomotor.evaluation.analyze import pca
    from visuomotor.runtime.run import load_policy
    from visuomotor.training.checkpoint import atomic_write_json

    env = make_task_env("compound-push", image_size=image_size)
    try:
        policy = load_policy(policy_dir, env)
        if not isinstance(policy, AttractorPolicy):
            raise ValueError("the vision probe and the closed-loop figures need a multiple-attractor LSTM policy")
        with one_torch_thread():  # one small step at a time: a second thread only waits (as the demo's runs)
            doc = _closed_loop_figures(policy, env, probe_starts, episodes, expert)
    finally:
        env.close()
    points, labels = doc.pop("_points", (np.zeros((0, 1)), []))
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "closed_loop.json", doc)
    if episodes > 0 and len(points):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        att = policy.decoder.attractors
        mean, axes, ratio = pca(np.concatenate([points, att]), 2)
        fig, ax = plt.subplots(figsize=(5, 4))
        for q in sorted(set(labels)):
            sel = (points[np.array(labels) == q] - mean) @ axes.T
            ax.scatter(sel[:, 0], sel[:, 1], s=6, label=f"at rest in {q} (closed loop)")
        a = (att - mean) @ axes.T
        ax.scatter(a[:, 0], a[:, 1], marker="*", s=160, c="k", label="attractors")
        for name, (x, y) in zip(policy.decoder.names, a, strict=True):
            ax.annotate(name, (x, y))
        ax.set_xlabel(f"PC1 ({ratio[0]:.0%})")
        ax.set_ylabel(f"PC2 ({ratio[1]:.0%})")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / "pca_closed_loop.png", dpi=100)
        plt.close(fig)
    return doc


def format_probe(doc: dict[str, Any]) -> str:
    """The confusion tables and the closed-loop distances as text."""
    lines = []
    probe = doc.get("vision_probe")
    if probe:
        for state, rows in sorted(probe["confusion"].items()):
            share = probe["per_attractor"][state]["follows_scene"]
            lines.append(f"at {state}: the started unit follows the scene in {share:.0%} of trials")
            for expected, started in sorted(rows.items()):
                counts = ", ".join(f"{u} {n}" for u, n in sorted(started.items(), key=lambda kv: -kv[1]))
                lines.append(f"  scene calls for {expected}: started {counts}")
    cl = doc.get("closed_loop_attractors")
    if cl:
        lines.append(
            f"closed loop, {cl['steps_at_rest']} steps at rest: hidden state to its state's attractor "
            f"{cl['in_E']:.3f}, to the others {cl['not_in_E']:.3f} (ratio {cl['ratio']:.2f}; decoding "
            f"threshold {cl['threshold']:.3f})"
        )
    return "\n".join(lines)
