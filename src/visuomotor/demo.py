"""``visuomotor demo``: the main job on the built-in task, with a report.

collect the default dataset -> train the spatial encoder -> train the multiple-attractor LSTM ->
evaluate it closed loop on every condition -> analyse its hidden states -> ``OUT/report.md``.
``OUT`` holds ``data.h5``, ``encoder/``, ``policy/``, ``results.json`` and the figures.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from visuomotor.data.collect import CollectConfig, collect
from visuomotor.data.inspect import format_summary, summarize
from visuomotor.encoders.train import EncoderTrainConfig, train_encoder
from visuomotor.envs import CONDITIONS, make_task_env
from visuomotor.evaluation.analyze import analyze
from visuomotor.evaluation.run import RunConfig, load_policy, run_episodes
from visuomotor.evaluation.trajectory import trajectory_rmse
from visuomotor.policies.train import PolicyTrainConfig, train_policy
from visuomotor.training.checkpoint import atomic_write_json, atomic_write_text


@dataclass
class DemoConfig:
    """``quick``: 5 demos at each start position one stroke from the goal (the top row), short training,
    5 episodes per condition on those positions (what CI runs)."""

    out: str = "runs/demo"
    quick: bool = False
    seed: int = 0
    encoder_epochs: int = 10
    policy_epochs: int = 300
    episodes: int = 100

    def __post_init__(self) -> None:
        if self.quick:
            self.encoder_epochs, self.policy_epochs, self.episodes = 4, 450, 5

    @property
    def demos_per_position(self) -> int:
        return 5 if self.quick else 3

    @property
    def max_pushes(self) -> int | None:
        """The quick run records and evaluates only the start positions one stroke from the goal (the
        grid's top row): short demos, so a few hundred training steps suffice."""
        return 1 if self.quick else None

    def run_config(self, policy: str, condition: str) -> RunConfig:
        return RunConfig(
            policy=policy, condition=condition, episodes=self.episodes, seed=self.seed, max_pushes=self.max_pushes
        )


def run_demo(config: DemoConfig, progress: bool = True) -> str:
    """Run the pipeline into ``config.out``; return the report (also written as ``report.md``)."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "config.json", asdict(config))
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    data = out / "data.h5"
    collected = collect(
        CollectConfig(
            out=str(data),
            demos_per_position=config.demos_per_position,
            max_pushes=config.max_pushes,
            seed=config.seed,
            overwrite=True,
        ),
        progress=progress,
    )
    times["collect"] = time.perf_counter() - t0
    summary = summarize(data)

    t = time.perf_counter()
    enc_dir = out / "encoder"
    _fresh(enc_dir)
    train_encoder(
        EncoderTrainConfig(
            data=str(data), out=str(enc_dir), model="spatial", epochs=config.encoder_epochs, seed=config.seed
        ),
        progress=progress,
    )
    times["encoder"] = time.perf_counter() - t

    t = time.perf_counter()
    pol_dir = out / "policy"
    _fresh(pol_dir)
    train_policy(
        PolicyTrainConfig(
            data=str(data), encoder=str(enc_dir), out=str(pol_dir), epochs=config.policy_epochs, seed=config.seed
        ),
        progress=progress,
    )
    times["policy"] = time.perf_counter() - t

    t = time.perf_counter()
    results: dict[str, Any] = {"conditions": {}}
    for condition in CONDITIONS:
        doc = run_episodes(
            config.run_config(str(pol_dir), condition),
            video=str(out / f"run_{condition}.mp4"),
            progress=progress,
        )
        atomic_write_json(out / f"run_{condition}.json", doc)
        results["conditions"][condition] = {k: doc[k] for k in ("success_rate", "success_ci95", "episodes")}
        results["conditions"][condition]["control_latency_ms"] = doc.get("control_latency_ms")
    times["evaluate"] = time.perf_counter() - t
    results["trajectory"] = trajectory_check(str(pol_dir), config)
    analysis = analyze(str(pol_dir), str(data), str(out / "analysis"))
    times["total"] = time.perf_counter() - t0
    results["seconds"] = times
    atomic_write_json(out / "results.json", results)
    report = _report(config, collected, summary, results, analysis, times)
    atomic_write_text(out / "report.md", report)
    return report


def trajectory_check(pol_dir: str, config: DemoConfig, episodes: int = 3) -> dict[str, Any]:
    """Closed-loop joint RMSE against the expert on the first evaluation episodes' trained positions,
    relative to holding the start posture (:mod:`visuomotor.evaluation.trajectory`)."""
    run = config.run_config(pol_dir, "trained")
    env = make_task_env("compound-push")
    try:
        policy = load_policy(pol_dir, env)
        rows = [
            trajectory_rmse(env, policy, config.seed + i, run.episode_options(i)["position"]) for i in range(episodes)
        ]
    finally:
        env.close()
    return {
        "episodes": rows,
        "median_ratio": float(np.median([r["ratio"] for r in rows])),
        "median_dtw_ratio": float(np.median([r["dtw_ratio"] for r in rows])),
    }


def _fresh(folder: Path) -> None:
    """A demo run retrains from scratch: drop the previous run's training state in that folder."""
    import shutil

    if (folder / "train_state").exists():
        shutil.rmtree(folder / "train_state")


def success_table(results: dict[str, Any]) -> str:
    rows = ["| condition | success | 95% Wilson interval | episodes |", "| --- | --- | --- | --- |"]
    for c, v in results["conditions"].items():
        lo, hi = v["success_ci95"]
        rows.append(f"| {c} | {v['success_rate'] * 100:.1f}% | {lo * 100:.1f}-{hi * 100:.1f}% | {v['episodes']} |")
    return "\n".join(rows)


def _report(config: DemoConfig, collected: dict, summary: dict, results: dict, analysis: dict, times: dict) -> str:
    d = analysis["distances"]
    lat = next((v["control_latency_ms"] for v in results["conditions"].values() if v.get("control_latency_ms")), None)
    lines = [
        "# visuomotor demo report",
        "",
        f"Configuration: `{json.dumps(asdict(config))}`",
        "",
        "## Closed-loop success of the multiple-attractor LSTM",
        "",
        success_table(results),
        "",
        (f"Control step (encode + LSTM step): median {lat['median']:.2f} ms, p95 {lat['p95']:.2f} ms." if lat else ""),
        "",
        "Closed-loop joint trajectory against the expert's from the same start (RMSE step by step over the "
        "expert's episode, and after time alignment by dynamic time warping; `hold` = standing still at the "
        "start posture; ratio = policy / hold):",
        "",
        "| seed | position (cm) | policy RMSE (rad) | hold RMSE (rad) | ratio | time-aligned ratio |",
        "| --- | --- | --- | --- | --- | --- |",
        *(
            f"| {r['seed']} | ({r['position'][0] * 100:.0f}, {r['position'][1] * 100:.0f}) | "
            f"{r['policy_rmse_rad']:.3f} | {r['hold_rmse_rad']:.3f} | {r['ratio']:.2f} | {r['dtw_ratio']:.2f} |"
            for r in results["trajectory"]["episodes"]
        ),
        "",
        "## Attractors",
        "",
        f"Mean `||H_p(T) - H_q(0)||` over pairs in E: {d['in_E']:.3f}; over pairs not in E: {d['not_in_E']:.3f} "
        f"(ratio {d['ratio']:.2f}).",
        "",
        "![hidden-state PCA](analysis/pca_2d.png)",
        "",
        "Loss curves: ![policy loss](policy/loss_curves.png) ![encoder loss](encoder/loss_curves.png)",
        "",
        "Videos: " + ", ".join(f"`run_{c}.mp4`" for c in CONDITIONS) + " (first episode of each condition, with the "
        "unit, the decoded attractor and the arm's actual state written on each frame).",
        "",
        "## Data",
        "",
        f"{collected['demos']} demos, {collected['steps']} steps.",
        "",
        "```",
        format_summary(summary),
        "```",
        "",
        "Time (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()),
        "",
    ]
    return "\n".join(lines)
