"""A live per-step log of a robot episode: every finished step readable after a kill at any moment.

One file per episode: a JSON header line (``{"format": "visuomotor-steps", "version": 1, "image":
[H, W, 3], "joints": J, "commands": C}``; ``commands`` is ``J`` when absent: joint targets), then one
record per control step: ``uint32 length``, ``uint32 crc32`` of the payload, the payload (image bytes,
measured joints float32 ``[J]``, command sent float32 ``[C]``, time since the
episode started float64, step latency float64, the decoded state as 32 bytes). Each record is flushed
to the operating system when written, so a killed process loses nothing that was written; the reader
stops at the first torn or corrupt record (the one being written at the kill) and says so.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

MAGIC = "visuomotor-steps"
VERSION = 1
_PREFIX = struct.Struct("<II")
_STATE_BYTES = 32


@dataclass
class Steps:
    """The steps of one log: ``images [T, H, W, 3]``, ``joints``/``commands [T, J]``, ``times``,
    ``latencies [T]`` (seconds), ``states`` (decoded, ``""`` when the policy decodes none) and
    ``torn``: whether the log ended in a partial record (the process was killed while writing it)."""

    images: np.ndarray
    joints: np.ndarray
    #: ``[T, C]``: the robot's commands as sent (``C = J`` for joint targets).
    commands: np.ndarray
    times: np.ndarray
    latencies: np.ndarray
    states: list[str]
    torn: bool


class StepLogWriter:
    """Appends steps to ``path`` (created; an existing file is refused)."""

    def __init__(
        self, path: str | os.PathLike, image_shape: tuple[int, ...], joints: int, commands: int | None = None
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.image_shape, self.joints = tuple(int(s) for s in image_shape), int(joints)
        self.commands = self.joints if commands is None else int(commands)
        self._file: BinaryIO | None = open(self.path, "xb")  # noqa: SIM115  (closed in close())
        header = {
            "format": MAGIC,
            "version": VERSION,
            "image": list(self.image_shape),
            "joints": self.joints,
            "commands": self.commands,
        }
        self._file.write((json.dumps(header) + "\n").encode())
        self._file.flush()

    def append(
        self, image: np.ndarray, joints: np.ndarray, command: np.ndarray, t: float, latency: float, state: str = ""
    ) -> None:
        if self._file is None:
            raise ValueError(f"{self.path}: the step log was closed")
        if tuple(image.shape) != self.image_shape or image.dtype != np.uint8:
            raise ValueError(f"{self.path}: image {image.dtype} {image.shape}, the log holds uint8 {self.image_shape}")
        payload = b"".join(
            [
                np.ascontiguousarray(image).tobytes(),
                np.asarray(joints, dtype="<f4").reshape(self.joints).tobytes(),
                np.asarray(command, dtype="<f4").reshape(self.commands).tobytes(),
                struct.pack("<dd", float(t), float(latency)),
                state.encode()[:_STATE_BYTES].ljust(_STATE_BYTES, b"\0"),
            ]
        )
        self._file.write(_PREFIX.pack(len(payload), zlib.crc32(payload)) + payload)
        self._file.flush()  # in the OS's hands: survives the process being killed

    def close(self) -> None:
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._file = None

    def __enter__(self) -> StepLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_step_log(path: str | os.PathLike) -> Steps:
    """Every complete record of a step log; a torn last record is dropped (``Steps.torn``).

    Raises ``ValueError`` naming the file for a missing or foreign header, or a corrupt record that is
    not the last (bytes changed after writing).
    """
    path = Path(path)
    data = path.read_bytes()
    line_end = data.find(b"\n")
    try:
        header = json.loads(data[:line_end]) if line_end > 0 else None
    except (UnicodeDecodeError, json.JSONDecodeError):
        header = None
    if not isinstance(header, dict) or header.get("format") != MAGIC:
        raise ValueError(f"{path}: not a visuomotor step log (no header line)")
    if header.get("version") != VERSION:
        raise ValueError(f"{path}: step log version {header.get('version')!r}; this version reads {VERSION}")
    shape, j = tuple(int(s) for s in header["image"]), int(header["joints"])
    c = int(header.get("commands", j))
    n_image = int(np.prod(shape))
    size = n_image + 4 * (j + c) + 16 + _STATE_BYTES
    images: list[np.ndarray] = []
    joints: list[np.ndarray] = []
    commands: list[np.ndarray] = []
    times: list[float] = []
    latencies: list[float] = []
    states: list[str] = []
    pos, torn = line_end + 1, False
    while pos < len(data):
        if pos + _PREFIX.size > len(data):
            torn = True
            break
        length, crc = _PREFIX.unpack_from(data, pos)
        payload = data[pos + _PREFIX.size : pos + _PREFIX.size + length]
        last = pos + _PREFIX.size + length >= len(data)
        if length != size or len(payload) != length or zlib.crc32(payload) != crc:
            if last:
                torn = True
                break
            raise ValueError(f"{path}: step {len(times)} is corrupt (length or checksum)")
        images.append(np.frombuffer(payload, np.uint8, n_image).reshape(shape))
        joints.append(np.frombuffer(payload, "<f4", j, n_image))
        commands.append(np.frombuffer(payload, "<f4", c, n_image + 4 * j))
        t, lat = struct.unpack_from("<dd", payload, n_image + 4 * (j + c))
        times.append(t)
        latencies.append(lat)
        states.append(payload[n_image + 4 * (j + c) + 16 :].rstrip(b"\0").decode(errors="replace"))
        pos += _PREFIX.size + length
    return Steps(
        images=np.stack(images) if images else np.zeros((0, *shape), np.uint8),
        joints=np.stack(joints) if joints else np.zeros((0, j), np.float32),
        commands=np.stack(commands) if commands else np.zeros((0, c), np.float32),
        times=np.asarray(times, np.float64),
        latencies=np.asarray(latencies, np.float64),
        states=states,
        torn=torn,
    )
