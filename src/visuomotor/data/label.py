"""``visuomotor label``: add or replace the unit labels of an episode file from a JSON or CSV file.

The labels name each demo's units and their steps; the states come from the task graph (the file's, or
``--task-graph``), and every demo's units must tile it, chain and follow the graph
(:func:`~visuomotor.data.episodes.check_units`). The file is rewritten as one change: the old one stays
whole until the new one is complete.

Label files::

    JSON  {"demo_0": [{"name": "approach", "t_start": 0, "t_end": 41}, ...], "demo_1": [...]}
    CSV   demo,name,t_start,t_end     (one row per unit; demo as ``demo_0`` or ``0``)
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from visuomotor.data.episodes import DatasetError, EpisodeDataset, EpisodeWriter, check_units
from visuomotor.envs.task_graph import TaskGraph, UnitSegment


def read_label_file(path: str | Path) -> dict[str, list[tuple[str, int, int]]]:
    """``{"demo_<i>": [(unit, t_start, t_end), ...]}`` from a JSON or CSV label file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"--units {path}: cannot read it ({exc.strerror or exc})") from exc
    rows: dict[str, list[tuple[str, int, int]]] = {}
    try:
        if path.suffix.lower() == ".csv":
            reader = csv.DictReader(text.splitlines())
            missing = {"demo", "name", "t_start", "t_end"} - set(reader.fieldnames or [])
            if missing:
                raise ValueError(f"the header lacks {sorted(missing)} (demo,name,t_start,t_end)")
            for r in reader:
                rows.setdefault(_demo_key(r["demo"]), []).append((r["name"], int(r["t_start"]), int(r["t_end"])))
        else:
            doc = json.loads(text)
            if not isinstance(doc, dict):
                raise ValueError("a JSON label file is an object of demos")
            for demo, units in doc.items():
                if not isinstance(units, list):
                    raise ValueError(f"{demo}: a list of units")
                rows[_demo_key(demo)] = [(str(u["name"]), int(u["t_start"]), int(u["t_end"])) for u in units]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--units {path}: {exc}") from exc
    return rows


def _demo_key(demo: Any) -> str:
    text = str(demo).strip()
    index = text.removeprefix("demo_")
    if not index.isdigit():
        raise ValueError(f"demo {demo!r}: name it demo_<i> or <i>")
    return f"demo_{int(index)}"


def label_dataset(
    path: str | Path, units: str | Path, graph: TaskGraph | None = None, preview: str | Path | None = None
) -> dict[str, Any]:
    """Replace the units of the demos ``units`` names; return ``{"demos": n labelled, "file": path}``."""
    path = Path(path)
    labels = read_label_file(units)
    with EpisodeDataset(path) as ds:
        graph = graph or ds.task_graph
        if graph is None:
            raise ValueError(f"{path} has no task graph: pass --task-graph FILE.json")
        unknown = sorted(set(labels) - set(ds.keys))
        if unknown:
            raise DatasetError(path, f"--units {units} names demos the file does not have: {unknown[:5]}")
        episodes = []
        for key in ds.keys:
            ep = ds.load(key)
            if key in labels:
                ep.units = [_segment(graph, name, s, e, f"--units {units} [{key}]") for name, s, e in labels[key]]
            where = f"--units {units} [{key}]" if key in labels else f"{path} [{key}]"
            if ep.units is not None:
                check_units(ep.units, ep.num_samples, where, graph)
            episodes.append(ep)
        env_id, env_kwargs, fps, extra = ds.env_id, ds.env_kwargs, ds.fps, ds.collect_config
    attrs = {"collect_config": extra} if extra is not None else None
    with EpisodeWriter(path, env_id, env_kwargs, fps, graph, overwrite=True, attrs=attrs) as writer:
        for ep in episodes:
            writer.append(ep)
    if preview is not None:
        write_previews(path, preview)
    return {"file": str(path), "demos": len(labels)}


def _segment(graph: TaskGraph, name: str, start: int, end: int, where: str) -> UnitSegment:
    if name not in graph.unit_names:
        raise ValueError(f"{where}: unit {name!r} is not a unit of task graph {graph.name!r}: {list(graph.unit_names)}")
    unit = graph.unit(name)
    return UnitSegment(name, unit.from_state, unit.to_state, start, end)


def write_previews(path: str | Path, out: str | Path, size: int = 128) -> list[Path]:
    """One contact sheet per demo, ``OUT/demo_<i>.png``: the first frame of every unit and the last frame,
    each with its step and unit written on it, so the boundaries can be checked by eye."""
    import numpy as np
    from PIL import Image

    from visuomotor.data.video import annotate

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    with EpisodeDataset(path) as ds:
        for key in ds.keys:
            ep = ds.load(key)
            cells = [(u.t_start, f"{u.name} ({u.from_state}->{u.to_state})") for u in ep.units or []]
            cells.append((ep.num_samples - 1, "last frame"))
            tiles = [annotate(ep.images[t], [f"{key} t={t}", text], size) for t, text in cells]
            sheet = Image.fromarray(np.concatenate(tiles, axis=1))
            target = out / f"{key}.png"
            sheet.save(target)
            written.append(target)
    return written
