"""Summaries and videos of episode files (``visuomotor inspect``)."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from visuomotor.data.episodes import EpisodeDataset
from visuomotor.data.video import annotate, write_video


def _stats(values: list[int]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {"min": int(a.min()), "mean": round(float(a.mean()), 2), "max": int(a.max())} if a.size else {}


def summarize(path: str | Path) -> dict[str, Any]:
    """Demos, steps, lengths, unit counts and lengths, shapes, fps and the task graph of a file."""
    with EpisodeDataset(path) as ds:
        lengths: list[int] = []
        unit_counts: Counter[str] = Counter()
        unit_lengths: dict[str, list[int]] = defaultdict(list)
        conditions: Counter[str] = Counter()
        shapes: dict[str, list[int]] = {}
        for ep in ds:
            lengths.append(ep.num_samples)
            conditions[str(ep.reset_options.get("condition", "?"))] += 1
            for u in ep.units or []:
                unit_counts[u.name] += 1
                unit_lengths[u.name].append(u.t_end - u.t_start)
            shapes = {
                "image": list(ep.images.shape[1:]),
                "joints": list(ep.joints.shape[1:]),
                "actions": list(ep.actions.shape[1:]),
                "states": list(ep.states.shape[1:]),
            }
        collect_config = ds.collect_config
        graph = ds.task_graph
        return {
            "file": str(path),
            "env_id": ds.env_id,
            "env_kwargs": ds.env_kwargs,
            "fps": ds.fps,
            "demos": len(ds),
            "steps": ds.total,
            "episode_length": _stats(lengths),
            "conditions": dict(conditions),
            "unit_counts": {k: unit_counts[k] for k in (graph.unit_names if graph else sorted(unit_counts))},
            "unit_length": {k: _stats(v) for k, v in unit_lengths.items()},
            "shapes": shapes,
            "task_graph": graph.to_dict() if graph else None,
            "collect_config": collect_config,
        }


def format_summary(s: dict[str, Any]) -> str:
    lines = [
        f"{s['file']}: {s['demos']} demos, {s['steps']} steps at {s['fps']:g} fps ({s['env_id']})",
        f"  episode length  min {s['episode_length'].get('min')}  mean {s['episode_length'].get('mean')}"
        f"  max {s['episode_length'].get('max')}",
        f"  conditions      {s['conditions']}",
        "  shapes          " + "  ".join(f"{k} {v}" for k, v in s["shapes"].items()),
    ]
    if s["unit_counts"]:
        lines.append("  unit               count  length min/mean/max")
        for name, n in s["unit_counts"].items():
            st = s["unit_length"].get(name, {})
            lines.append(f"    {name:<19}{n:>4}  {st.get('min', '-')}/{st.get('mean', '-')}/{st.get('max', '-')}")
    g = s["task_graph"]
    if g:
        lines.append(f"  task graph      {g['name']}: states {g['states']}")
        for u in g["units"]:
            lines.append(f"    {u['name']:<19}{u['from_state']} -> {u['to_state']}")
        lines.append("  constraint pairs E: " + ", ".join(f"({p},{q})" for p, q in g["constraint_pairs"]))
    return "\n".join(lines)


def demo_video(path: str | Path, demo: int, out: str | Path, size: int = 256) -> Path:
    """Write demo ``demo`` as a video with the current unit and step written on each frame."""
    with EpisodeDataset(path) as ds:
        if not 0 <= demo < len(ds):
            raise IndexError(f"{path}: --demo {demo} out of range; the file has {len(ds)} demos (0..{len(ds) - 1})")
        ep = ds.load(demo)
    names = ["-"] * ep.num_samples
    for u in ep.units or []:
        for t in range(u.t_start, u.t_end):
            names[t] = f"{u.name} ({u.from_state}->{u.to_state})"
    frames = [annotate(img, [f"demo {demo}  t={t}", names[t]], size) for t, img in enumerate(ep.images)]
    return write_video(out, frames, fps=10.0)
