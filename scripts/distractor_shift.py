"""How far the distractor condition's parts move an encoder's kept feature points, per readout.

The scripted expert (or ``--policy DIR``, which sees the full distractor scene) runs the distractor
condition at the trained grid positions; the same joint commands drive three more copies of the scene
that show only the extra object, only the changed table colour, or neither (the distractor is visual
only, so all four follow one trajectory, which the script checks). Every ``--every``-th frame of each
copy is encoded with each readout of the encoder
(the whole-map expectation, a peak window ``peakR``, a sharpened map ``sharpK``), and the kept points'
shift against the clean copy is summarised per part: mean and 95th percentile of ``|shift|`` in the
normalised features, next to the features' spread over the trajectories and their roughness (mean
``|second difference|``). docs/encoders.md and docs/policy.md quote its output.

    python scripts/distractor_shift.py --encoder runs/demo/encoder --episodes 6 --json OUT.json
    python scripts/distractor_shift.py --encoder runs/demo/encoder --policy runs/demo/policy --readouts whole
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import torch

from visuomotor.encoders import load_encoder
from visuomotor.envs import make_task_env
from visuomotor.evaluation.run import RunConfig, load_policy
from visuomotor.training.checkpoint import atomic_write_json

PARTS = ("both", "object", "table")


def _rounded(values: np.ndarray) -> list[float]:
    return [round(float(v), 3) for v in values]


def parse_readout(name: str) -> tuple[int, float]:
    """``whole`` -> (0, 1), ``peak4`` -> (4, 1), ``sharp2`` -> (0, 2): (readout_window, readout_sharpness)."""
    if name == "whole":
        return 0, 1.0
    if name.startswith("peak"):
        return int(name[4:]), 1.0
    if name.startswith("sharp"):
        return 0, float(name[5:])
    raise ValueError(f"readout {name!r}: use whole, peakR or sharpK")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoder", required=True)
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--every", type=int, default=2, help="encode every N-th frame")
    parser.add_argument("--readouts", default="whole,peak4,sharp2,sharp3,sharp5")
    parser.add_argument("--policy", default="expert", help="who drives: 'expert' or a policy folder")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    encoder = load_encoder(args.encoder).eval()
    readouts = {name: parse_readout(name) for name in args.readouts.split(",")}
    envs = {part: make_task_env("compound-push", image_size=64) for part in (*PARTS, "clean")}
    run = RunConfig(condition="distractor")
    frames: dict[str, list[list[np.ndarray]]] = {part: [] for part in envs}
    driver = load_policy(args.policy, envs["both"])
    for i in range(args.episodes):
        options = run.episode_options(i)
        scene = {
            "both": options,
            "object": {**options, "distractor_parts": "object"},
            "table": {**options, "distractor_parts": "table"},
            "clean": {"condition": "trained", "position": options["position"]},
        }
        obs = {part: env.reset(seed=i, options=scene[part])[0] for part, env in envs.items()}
        for part in envs:
            frames[part].append([])
        driver.reset(i)
        done, t = False, 0
        while not done:
            if t % args.every == 0:
                for part in envs:
                    frames[part][-1].append(obs[part]["image"])
            action = driver.act(obs["both"])
            for part, env in envs.items():
                obs[part], _, term, trunc, _ = env.step(action)
                done = done or term or trunc
            t += 1
        joints = [obs[part]["joints"] for part in envs]
        if not all(np.allclose(j, joints[0]) for j in joints):
            raise RuntimeError("the copies of the scene diverged: the distractor is not visual only")
    for env in envs.values():
        env.close()

    report: dict[str, Any] = {"encoder": args.encoder, "driver": args.policy, "episodes": args.episodes, "readouts": {}}
    for name, (window, sharpness) in readouts.items():
        encoder.config.readout_window, encoder.config.readout_sharpness = window, sharpness
        feats = {
            part: [encoder.encode(torch.from_numpy(np.stack(ep)).permute(0, 3, 1, 2)).numpy() for ep in eps]
            for part, eps in frames.items()
        }
        clean = np.concatenate(feats["clean"])
        entry: dict[str, Any] = {
            "std": _rounded(clean.std(0)),
            "roughness": _rounded(np.mean([np.abs(np.diff(ep, 2, axis=0)).mean(0) for ep in feats["clean"]], axis=0)),
        }
        for part in PARTS:
            shift = np.abs(np.concatenate(feats[part]) - clean)
            entry[part] = {
                "mean": _rounded(shift.mean(0)),
                "p95": _rounded(np.percentile(shift, 95, axis=0)),
            }
        report["readouts"][name] = entry
        print(f"{name:8s} std {entry['std']} roughness {entry['roughness']}")
        for part in PARTS:
            print(f"    {part:6s} |shift| p95 {entry[part]['p95']} mean {entry[part]['mean']}")
    if args.json:
        atomic_write_json(args.json, report)


if __name__ == "__main__":
    main()
