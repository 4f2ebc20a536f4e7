"""Teleoperation input devices for ``visuomotor record`` (docs/robot.md).

A device is read once per control step and returns a :class:`TeleopInput`: a joint-space velocity
command (``delta``, rad per step, scaled by the recorder's speed) or an absolute ``target``, and the
operator's events:

- ``unit`` ends the current unit (the only one the task graph lets leave the current state);
  ``unit:N`` ends it as the N-th unit leaving the current state (1-based, in the graph's order);
  ``unit=NAME`` as the unit of that name;
- ``save`` writes the demonstration, ``discard`` drops it and starts it again, ``quit`` stops.

Devices: ``scripted:FILE.json`` (a recorded or written sequence: tests and replays), ``keyboard`` and
``gamepad`` (pygame: a window with the camera view), ``spacemouse`` (pyspacemouse); the last three
need their package and a display, imported only when chosen.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np


@dataclass
class TeleopInput:
    delta: np.ndarray | None = None
    target: np.ndarray | None = None
    events: list[str] = field(default_factory=list)


class TeleopDevice(Protocol):
    def read(self) -> TeleopInput: ...

    def show(self, image: np.ndarray, lines: list[str]) -> None:
        """The live view: the camera image and the status lines (the current unit, the keys)."""
        ...

    def close(self) -> None: ...


class ScriptedDevice:
    """Inputs from a JSON file: ``{"steps": [{"target": [...]} | {"delta": [...]}, "events": [...]}, ...]}``;
    after the last step it sends ``quit``. ``shown`` keeps every status line for inspection."""

    def __init__(self, path: str | Path) -> None:
        doc = json.loads(Path(path).read_text())
        steps = doc.get("steps") if isinstance(doc, dict) else None
        if not isinstance(steps, list):
            raise ValueError(f"{path}: a teleop script is {{'steps': [...]}}")
        self.steps: list[dict[str, Any]] = steps
        self.path, self.i = str(path), 0
        self.shown: list[list[str]] = []

    def read(self) -> TeleopInput:
        if self.i >= len(self.steps):
            return TeleopInput(events=["quit"])
        step = self.steps[self.i]
        self.i += 1
        target, delta = step.get("target"), step.get("delta")
        return TeleopInput(
            delta=None if delta is None else np.asarray(delta, np.float64),
            target=None if target is None else np.asarray(target, np.float64),
            events=[str(e) for e in step.get("events", [])],
        )

    def show(self, image: np.ndarray, lines: list[str]) -> None:
        self.shown.append(lines)

    def close(self) -> None:
        pass


#: Keyboard layout: (+, -) keys per joint, in joint order.
JOINT_KEYS = (("q", "a"), ("w", "s"), ("e", "d"), ("r", "f"), ("t", "g"), ("y", "h"), ("u", "j"), ("i", "k"))
KEY_HELP = "q/a w/s e/d ...: joints +/-   space: end unit (1-9: which)   enter: save   backspace: discard   esc: quit"


class PygameDevice:  # pragma: no cover  (needs a display and pygame)
    """Keyboard (held keys move joints) or the first gamepad (its axes, in joint order; button A ends
    the unit, start saves, back discards), with a window showing the camera and the status lines."""

    def __init__(self, joints: int, gamepad: bool = False, scale: int = 6) -> None:
        try:
            import pygame
        except ImportError as exc:
            raise ValueError("--teleop keyboard|gamepad needs pygame (pip install pygame)") from exc
        self.pg, self.joints, self.scale = pygame, joints, scale
        pygame.init()
        self.screen = pygame.display.set_mode((64 * scale + 360, 64 * scale))
        pygame.display.set_caption("visuomotor record")
        self.font = pygame.font.SysFont(None, 22)
        self.pad = None
        if gamepad:
            pygame.joystick.init()
            if pygame.joystick.get_count() == 0:
                raise ValueError("--teleop gamepad: no gamepad found")
            self.pad = pygame.joystick.Joystick(0)

    def read(self) -> TeleopInput:
        pg, events = self.pg, []
        for ev in pg.event.get():
            if ev.type == pg.QUIT:
                events.append("quit")
            elif ev.type == pg.KEYDOWN:
                name = pg.key.name(ev.key)
                if name == "space":
                    events.append("unit")
                elif name.isdigit() and name != "0":
                    events.append(f"unit:{name}")
                elif name in ("return", "enter"):
                    events.append("save")
                elif name == "backspace":
                    events.append("discard")
                elif name == "escape":
                    events.append("quit")
            elif ev.type == pg.JOYBUTTONDOWN:
                events.append({0: "unit", 7: "save", 6: "discard"}.get(ev.button, ""))
        delta = np.zeros(self.joints)
        if self.pad is not None:
            for j in range(min(self.joints, self.pad.get_numaxes())):
                v = self.pad.get_axis(j)
                delta[j] = v if abs(v) > 0.1 else 0.0
        else:
            held = pg.key.get_pressed()
            for j, (up, down) in enumerate(JOINT_KEYS[: self.joints]):
                delta[j] = float(held[pg.key.key_code(up)]) - float(held[pg.key.key_code(down)])
        return TeleopInput(delta=delta, events=[e for e in events if e])

    def show(self, image: np.ndarray, lines: list[str]) -> None:
        pg = self.pg
        surface = pg.surfarray.make_surface(np.ascontiguousarray(image.transpose(1, 0, 2)))
        self.screen.fill((20, 20, 20))
        self.screen.blit(pg.transform.scale(surface, (64 * self.scale, 64 * self.scale)), (0, 0))
        for k, line in enumerate([*lines, *KEY_HELP.split("   ")]):
            self.screen.blit(self.font.render(line, True, (230, 230, 230)), (64 * self.scale + 10, 10 + 22 * k))
        pg.display.flip()

    def close(self) -> None:
        self.pg.quit()


class SpaceMouseDevice:  # pragma: no cover  (needs the device)
    """A 3Dconnexion SpaceMouse (pyspacemouse): its six axes drive the first six joints; the left
    button ends the unit, the right one saves."""

    def __init__(self, joints: int) -> None:
        try:
            import pyspacemouse
        except ImportError as exc:
            raise ValueError("--teleop spacemouse needs pyspacemouse (pip install pyspacemouse)") from exc
        if not pyspacemouse.open():
            raise ValueError("--teleop spacemouse: no SpaceMouse found")
        self.sm, self.joints, self.buttons = pyspacemouse, joints, [0, 0]

    def read(self) -> TeleopInput:
        s = self.sm.read()
        axes = [s.x, s.y, s.z, s.roll, s.pitch, s.yaw]
        delta = np.zeros(self.joints)
        delta[: min(6, self.joints)] = axes[: self.joints]
        events = []
        for b, event in ((0, "unit"), (1, "save")):
            if s.buttons[b] and not self.buttons[b]:
                events.append(event)
        self.buttons = list(s.buttons[:2])
        return TeleopInput(delta=delta, events=events)

    def show(self, image: np.ndarray, lines: list[str]) -> None:
        pass

    def close(self) -> None:
        self.sm.close()


def make_device(spec: str, joints: int) -> TeleopDevice:
    """``scripted:FILE.json``, ``keyboard``, ``gamepad`` or ``spacemouse``."""
    if spec.startswith("scripted:"):
        return ScriptedDevice(spec.split(":", 1)[1])
    if spec == "keyboard":
        return PygameDevice(joints)
    if spec == "gamepad":
        return PygameDevice(joints, gamepad=True)
    if spec == "spacemouse":
        return SpaceMouseDevice(joints)
    raise ValueError(f"--teleop {spec!r}: keyboard, gamepad, spacemouse or scripted:FILE.json")
