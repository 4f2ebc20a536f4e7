"""``visuomotor demo --pipeline spatial-rl``: every state kind of the learner on one task, one table.

``OUT/oracle``, ``OUT/blind`` and ``OUT/vision`` (the full pipeline: oracle stage -> images -> spatial
encoder -> vision stage); ``OUT/vision_no_smoothness`` and ``OUT/vision_cae`` reuse the vision run's
stage-1 controllers and images (the same trials) and train their own encoder; ``OUT/oracle_gps`` runs
guided policy search from the oracle run's controllers (their trials counted too). ``OUT/results.json``
= ``{"states": {name: {"final_distance_cm", "trials_per_condition", "cost_per_iteration", ...}}}``, each
entry with its held-out positions' distance (``unseen_distance_cm``).
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from visuomotor.configs import load_preset
from visuomotor.rl.pipeline import JSON_KEYS, run_rl
from visuomotor.rl.run import config_for_env
from visuomotor.training.checkpoint import atomic_write_json, atomic_write_text

#: The five state kinds of the paper's comparison, then guided policy search from the oracle controllers.
VARIANTS = ("oracle", "vision", "vision_no_smoothness", "vision_cae", "blind", "oracle_gps")


@dataclass
class RLDemoSettings:
    """Iterations per run (oracle and blind), of the vision pipeline's stage 1 and stage 4 (5 rollouts
    each; on Pusher stage 4 takes 8, ``RLConfig.vision_samples``), image rollouts per condition: the
    vision pipeline's trials stay within 150 per condition (Pusher: 10 x 5 + 10 + 1 + 11 x 8 = 149). The
    full demo's; ``configs/rl-demo/quick.json`` holds the quick run's."""

    iterations: int = 20
    vision_stage1: int = 10
    vision_stage4: int = 11
    initial_conditions: int = 4
    test_rollouts: int = 10
    image_rollouts: int = 10
    epochs: int = 10
    gps_iterations: int = 10

    def __post_init__(self) -> None:
        small = {k: v for k, v in asdict(self).items() if not (isinstance(v, int) and v >= 1)}
        if small:
            raise ValueError(f"RLDemoSettings: every count must be an integer >= 1, got {small}")


@dataclass
class RLDemoConfig:
    out: str = "runs/demo_rl"
    env: str = "Pusher-v5"
    quick: bool = False
    seed: int = 0

    def settings(self) -> RLDemoSettings:
        """The run's counts: the ``quick`` or the ``default`` preset of ``configs/rl-demo/``."""
        return RLDemoSettings(**load_preset("rl-demo", "quick" if self.quick else "default"))


def run_rl_demo(config: RLDemoConfig, progress: bool = True) -> dict[str, Any]:
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    s = config.settings()
    results: dict[str, Any] = {}
    for name in VARIANTS:
        state = "vision" if name.startswith("vision") else name.removesuffix("_gps")
        folder = out / name
        if name == "oracle_gps" and not (folder / "controllers").exists():  # the oracle run's controllers
            shutil.copytree(out / "oracle", folder / "controllers")
        if name in ("vision_no_smoothness", "vision_cae"):  # same stage-1 controllers and images
            folder.mkdir(parents=True, exist_ok=True)
            if not (folder / "oracle").exists():
                shutil.copytree(out / "vision" / "oracle", folder / "oracle")
            if not (folder / "images.h5").exists():
                shutil.copyfile(out / "vision" / "images.h5", folder / "images.h5")
        rl_config = config_for_env(
            config.env,
            state=state,
            out=str(folder),
            iterations=s.vision_stage4 if state == "vision" else s.iterations,
            initial_conditions=s.initial_conditions,
            test_rollouts=s.test_rollouts,
            seed=config.seed,
            gps=name.endswith("_gps") or None,
            gps_iterations=s.gps_iterations,
        )
        doc = run_rl(
            rl_config,
            encoder_kind="cae" if name == "vision_cae" else "spatial",
            smoothness=name != "vision_no_smoothness",
            image_rollouts=s.image_rollouts,
            encoder_epochs=s.epochs,
            video=str(folder / "final.mp4") if name == "vision" else None,
            progress=progress,
            oracle_iterations=s.vision_stage1,
        )
        results[name] = {
            **{k: doc[k] for k in JSON_KEYS},
            "kept_iteration": doc["kept_iteration"],
            "unseen_distance_cm": {"mean": doc["unseen"]["mean_cm"], "std": doc["unseen"]["std_cm"]},
        }
    atomic_write_json(out / "results.json", {"states": results, "env": config.env, "settings": asdict(s)})
    atomic_write_text(out / "report.md", report(results, config))
    return results


def table(results: dict[str, Any]) -> str:
    lines = [
        "| state | final distance (cm), mean +- std | trials per condition | kept iteration per condition "
        "| held-out positions (cm) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, r in results.items():
        d, u = r["final_distance_cm"], r["unseen_distance_cm"]
        kept = r["kept_iteration"]
        kept = ", ".join(str(i) for i in kept) if isinstance(kept, list) else f"{kept} (one policy)"
        lines.append(
            f"| {name} | {d['mean']:.2f} +- {d['std']:.2f} | {r['trials_per_condition']} | {kept} "
            f"| {u['mean']:.2f} +- {u['std']:.2f} |"
        )
    return "\n".join(lines)


def report(results: dict[str, Any], config: RLDemoConfig) -> str:
    return (
        f"# Spatial-autoencoder RL on {config.env}{' (quick)' if config.quick else ''}\n\n"
        f"Final object-to-goal distance over the test rollouts (object perturbed within 2 cm of each initial\n"
        f"condition), and every rollout of every stage counted per condition. The kept iteration is the\n"
        f"sampled controller each condition returns (0: the stage's start; vision: of stage 4; oracle_gps: the\n"
        f"one policy's). Held-out positions: the object starts between two conditions, where no training\n"
        f"rollout put it, run by the nearest condition's controller (oracle_gps: the policy).\n\n{table(results)}\n\n"
        "Cost curves: `*/curves.png` (vision: `vision/vision/curves.png`); video of the final vision "
        "controllers with the feature points: `vision/final.mp4`.\n"
    )
