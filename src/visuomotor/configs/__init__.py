"""Presets: JSON files that fix what a pipeline's stages take beyond each command's typed defaults.

``configs/<pipeline>/<name>.json`` in the package (``visuomotor demo --preset quick``), or the path of
such a file. A preset holds only the settings in which it differs from the typed configs' defaults;
every run folder stores the configs it resolved to.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

HERE = Path(__file__).parent


def preset_names(pipeline: str) -> list[str]:
    """The presets shipped for ``pipeline`` (e.g. ``"attractor"``)."""
    return sorted(p.stem for p in (HERE / pipeline).glob("*.json"))


def load_preset(pipeline: str, name: str) -> dict[str, Any]:
    """The preset ``name`` of ``pipeline``, or the JSON file at path ``name``; a clear error otherwise."""
    path = Path(name) if name.endswith(".json") else HERE / pipeline / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"no {pipeline} preset {name!r}; shipped: {preset_names(pipeline)}, or pass a .json file")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a preset is a JSON object of sections, got {type(doc).__name__}")
    return doc
