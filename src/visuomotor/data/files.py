"""File helpers the writers share (no numerics imported)."""

from __future__ import annotations

import os
from pathlib import Path


def process_running(pid: int) -> bool:
    """Whether process ``pid`` exists (another user's counts): whose temporary files may not be removed."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def fsync_file(path: str | os.PathLike) -> None:
    """Flush a written file to disk before it is moved into place (so a crash cannot publish a hole)."""
    fd = os.open(Path(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
