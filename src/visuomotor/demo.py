"""``visuomotor demo``: the main job on the built-in task, with a report.

Today it records the default dataset, summarises it, writes a video of one demonstration and
measures the scripted expert (the upper bound for learned policies) on every condition.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from visuomotor.data.collect import CollectConfig, collect
from visuomotor.data.inspect import demo_video, format_summary, summarize
from visuomotor.envs import CONDITIONS
from visuomotor.evaluation.run import RunConfig, run_episodes


@dataclass
class DemoConfig:
    """``quick``: one demo per position and 5 evaluation episodes per condition (CI-sized)."""

    out: str = "runs/demo"
    quick: bool = False
    seed: int = 0

    @property
    def demos_per_position(self) -> int:
        return 1 if self.quick else 3

    @property
    def eval_episodes(self) -> int:
        return 5 if self.quick else 100


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def run_demo(config: DemoConfig) -> str:
    """Run the pipeline into ``config.out``; return the report text (also written as ``report.md``)."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_text(out / "config.json", json.dumps(asdict(config), indent=2) + "\n")
    t0 = time.perf_counter()
    data = out / "data.h5"
    collected = collect(
        CollectConfig(out=str(data), demos_per_position=config.demos_per_position, seed=config.seed, overwrite=True)
    )
    summary = summarize(data)
    _atomic_text(out / "dataset.json", json.dumps(summary, indent=2) + "\n")
    demo_video(data, 0, out / "demo_0.mp4")
    expert: dict[str, dict] = {}
    for condition in CONDITIONS:
        doc = run_episodes(RunConfig(condition=condition, episodes=config.eval_episodes, seed=config.seed))
        expert[condition] = {k: doc[k] for k in ("success_rate", "success_ci95", "episodes")}
    _atomic_text(out / "expert.json", json.dumps({"conditions": expert}, indent=2) + "\n")
    rows = [
        f"| {c} | {v['success_rate'] * 100:.1f}% | {v['success_ci95'][0] * 100:.1f}-{v['success_ci95'][1] * 100:.1f}% "
        f"| {v['episodes']} |"
        for c, v in expert.items()
    ]
    report = "\n".join(
        [
            "# visuomotor demo report",
            "",
            f"Dataset: `{data}`, {collected['demos']} demos, {collected['steps']} steps, "
            f"recorded in {collected['seconds']:.1f} s. Video of demo 0: `demo_0.mp4`.",
            "",
            "```",
            format_summary(summary),
            "```",
            "",
            "Scripted expert (upper bound), closed loop, `visuomotor run --policy expert --condition C "
            f"--episodes {config.eval_episodes} --seed {config.seed}`:",
            "",
            "| condition | success | 95% Wilson interval | episodes |",
            "| --- | --- | --- | --- |",
            *rows,
            "",
            f"Total time: {time.perf_counter() - t0:.1f} s.",
            "",
        ]
    )
    _atomic_text(out / "report.md", report)
    return report
