"""Presets: JSON files that fix what a pipeline's stages take beyond each command's typed defaults.

``configs/<pipeline>/<name>.json`` in the package (``visuomotor demo --preset quick``), or the path of
such a file. A preset holds only the settings in which it differs from the typed configs' defaults;
every run folder stores the configs it resolved to.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from visuomotor import jsonfile

HERE = Path(__file__).parent

#: JSON values a scalar field accepts (a bool is not a number here; an int is a float).
_SCALARS: dict[Any, Callable[[Any], bool]] = {
    int: lambda v: isinstance(v, int) and not isinstance(v, bool),
    float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    bool: lambda v: isinstance(v, bool),
    str: lambda v: isinstance(v, str),
}


def check_fields(cls: type, values: Any, where: str) -> dict[str, Any]:
    """``values`` checked as settings of the dataclass ``cls``: a JSON object whose fields ``cls`` has,
    each scalar of its field's type; a ``ValueError`` naming ``where`` and the field otherwise."""
    if not isinstance(values, dict):
        raise ValueError(f"{where}: settings must be a JSON object, got {type(values).__name__}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown}; {cls.__name__} has {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    for name, value in values.items():
        expected = hints.get(name)
        if expected is not None and expected in _SCALARS and not _SCALARS[expected](value):
            raise ValueError(f"{where}: field {name!r} must be {expected.__name__}, got {value!r}")
    return values


def preset_names(pipeline: str) -> list[str]:
    """The presets shipped for ``pipeline`` (e.g. ``"attractor"``)."""
    return sorted(p.stem for p in (HERE / pipeline).glob("*.json"))


def load_preset(pipeline: str, name: str) -> dict[str, Any]:
    """The preset ``name`` of ``pipeline``, or the JSON file at path ``name``; a clear error otherwise."""
    path = Path(name) if name.endswith(".json") else HERE / pipeline / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"no {pipeline} preset {name!r}; shipped: {preset_names(pipeline)}, or pass a .json file")
    doc = jsonfile.read(path)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a preset is a JSON object of sections, got {type(doc).__name__}")
    return doc
