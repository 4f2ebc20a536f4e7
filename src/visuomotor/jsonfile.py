"""JSON read from files and sockets that a user or another process wrote: every failure a ``ValueError``
naming where the text came from (bad UTF-8, bad JSON, a document nested too deeply to parse)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


class JSONTextError(ValueError):
    """Text that is not a JSON document this program can read."""


def _no_constant(name: str) -> float:
    raise JSONTextError(f"{name} is not JSON (only finite numbers are)")


def loads(text: str | bytes, where: str, allow_constants: bool = True) -> Any:
    """The JSON document in ``text``; a :class:`JSONTextError` naming ``where`` when it is not one.

    ``allow_constants=False`` also refuses Python's ``NaN`` / ``Infinity`` extensions (a protocol
    message: a non-finite number must never pass as data)."""
    try:
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        if allow_constants:
            return json.loads(text)
        return json.loads(text, parse_constant=_no_constant)
    except UnicodeDecodeError as exc:
        raise JSONTextError(f"{where}: not UTF-8 text ({exc})") from exc
    except RecursionError as exc:
        raise JSONTextError(f"{where}: JSON nested too deeply to read") from exc
    except JSONTextError as exc:
        raise JSONTextError(f"{where}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise JSONTextError(f"{where}: not valid JSON ({exc})") from exc


def read(path: str | Path) -> Any:
    """The JSON document in the file at ``path`` (``OSError`` when it cannot be read)."""
    return loads(Path(path).read_bytes(), str(path))
