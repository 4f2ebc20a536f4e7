"""Task graphs: states are attractors, units are transitions (Kase et al. 2019, sec. III-A, steps 1-2).

From the graph follows the constraint set of the attractor loss (eq. for ``L_constraint``):
``E = {(p, q) : unit p ends in the state where unit q starts}``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class Unit:
    """One sensorimotor unit: a transition from one attractor state to another."""

    name: str
    from_state: str
    to_state: str
    when: str = ""


@dataclass(frozen=True)
class UnitSegment:
    """One labelled unit of an episode: rows ``t_start <= t < t_end`` of its arrays."""

    name: str
    from_state: str
    to_state: str
    t_start: int
    t_end: int


@dataclass(frozen=True)
class TaskGraph:
    """A pseudo state machine of sensorimotor units; serialises to JSON stored with every dataset."""

    name: str
    states: tuple[str, ...]
    units: tuple[Unit, ...]
    start_state: str
    final_state: str
    version: int = field(default=1)

    def __post_init__(self) -> None:
        if len(set(self.states)) != len(self.states):
            raise ValueError(f"task graph {self.name!r}: duplicate state names in {self.states}")
        names = [u.name for u in self.units]
        if len(set(names)) != len(names):
            raise ValueError(f"task graph {self.name!r}: duplicate unit names in {names}")
        for u in self.units:
            for s in (u.from_state, u.to_state):
                if s not in self.states:
                    raise ValueError(f"task graph {self.name!r}: unit {u.name!r} uses unknown state {s!r}")
        for s in (self.start_state, self.final_state):
            if s not in self.states:
                raise ValueError(f"task graph {self.name!r}: unknown start/final state {s!r}")
        if not self.units:
            raise ValueError(f"task graph {self.name!r}: no units")
        reached, frontier = {self.start_state}, [self.start_state]
        while frontier:
            here = frontier.pop()
            for u in self.units_from(here):
                if u.to_state not in reached:
                    reached.add(u.to_state)
                    frontier.append(u.to_state)
        unreachable = [s for s in self.states if s not in reached]
        if unreachable:
            raise ValueError(
                f"task graph {self.name!r}: states {unreachable} cannot be reached from {self.start_state!r}"
            )
        dead_ends = [s for s in self.states if s != self.final_state and not self.units_from(s)]
        if dead_ends:
            raise ValueError(
                f"task graph {self.name!r}: no unit leaves states {dead_ends} (only the final state may end)"
            )

    @property
    def unit_names(self) -> tuple[str, ...]:
        return tuple(u.name for u in self.units)

    def unit(self, name: str) -> Unit:
        for u in self.units:
            if u.name == name:
                return u
        raise KeyError(f"task graph {self.name!r} has no unit {name!r}; units: {list(self.unit_names)}")

    def unit_between(self, a: str, b: str) -> str:
        """The name of the unit from state ``a`` to state ``b`` (``"a->b"`` when the graph has none)."""
        return next((u.name for u in self.units if u.from_state == a and u.to_state == b), f"{a}->{b}")

    def units_from(self, state: str) -> tuple[Unit, ...]:
        """Units that may start in ``state``."""
        return tuple(u for u in self.units if u.from_state == state)

    def constraint_pairs(self) -> tuple[tuple[str, str], ...]:
        """The set E of ``(p, q)`` with unit p ending where unit q starts (docs/methods.md A1, A4)."""
        return tuple((p.name, q.name) for p in self.units for q in self.units if p.to_state == q.from_state)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["units"] = [asdict(u) for u in self.units]
        d["states"] = list(self.states)
        d["constraint_pairs"] = [list(pq) for pq in self.constraint_pairs()]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> TaskGraph:
        try:
            graph = cls(
                name=str(d["name"]),
                states=tuple(d["states"]),
                units=tuple(Unit(**u) for u in d["units"]),
                start_state=str(d["start_state"]),
                final_state=str(d["final_state"]),
                version=int(d.get("version", 1)),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not a task graph: missing or malformed field ({exc})") from exc
        stored = d.get("constraint_pairs")
        if stored is not None and [tuple(p) for p in stored] != list(graph.constraint_pairs()):
            raise ValueError(f"task graph {graph.name!r}: stored constraint pairs disagree with its units")
        return graph

    @classmethod
    def from_json(cls, text: str) -> TaskGraph:
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_file(cls, path: str) -> TaskGraph:
        """A task graph from a JSON file (``{"name", "states", "units": [{"name", "from_state", "to_state"}],
        "start_state", "final_state"}``); every fault is a ``ValueError`` naming the file."""
        try:
            with open(path) as f:
                doc = json.load(f)
            if not isinstance(doc, dict):
                raise ValueError("a task graph is a JSON object")
            return cls.from_dict(doc)
        except OSError as exc:
            raise ValueError(f"--task-graph {path}: cannot read it ({exc.strerror or exc})") from exc
        except (ValueError, TypeError) as exc:
            raise ValueError(f"--task-graph {path}: {exc}") from exc


#: States and units of ``compound-push`` (docs/task.md; the towel-rolling task of Kase et al. 2019).
COMPOUND_PUSH_GRAPH = TaskGraph(
    name="compound-push",
    states=("HOME", "AT_BLOCK", "READY"),
    units=(
        Unit("approach", "HOME", "READY", "block on the centre line"),
        Unit("approach_relocate", "HOME", "AT_BLOCK", "block off the centre line"),
        Unit("relocate", "AT_BLOCK", "READY", "slides the block onto the centre line"),
        Unit("push", "READY", "READY", "block on the line, not yet in the goal"),
        Unit("recover", "READY", "AT_BLOCK", "block knocked off the line"),
        Unit("finish", "READY", "HOME", "block in the goal"),
    ),
    start_state="HOME",
    final_state="HOME",
)


class UnitLabels:
    """A demonstrator's record of the units it runs: the closed segments, the open unit, the state it is in.

    ``step()`` counts a command; ``open_unit(name)`` starts a unit of ``graph`` at the current step,
    ``close_unit()`` ends it there (the state becomes its ``to_state``; ``done`` once in the final state).
    """

    def __init__(self, graph: TaskGraph, state: str) -> None:
        self.graph, self.state = graph, state
        self.segments: list[UnitSegment] = []
        self._open: tuple[Unit, int] | None = None
        self.done = False
        self.t = 0

    @property
    def current(self) -> str | None:
        return self._open[0].name if self._open else None

    def open_unit(self, name: str) -> None:
        self._open = (self.graph.unit(name), self.t)

    def close_unit(self) -> None:
        if self._open:
            unit, t0 = self._open
            self.segments.append(UnitSegment(unit.name, unit.from_state, unit.to_state, t0, self.t))
            self._open = None
            self.state = unit.to_state
            self.done = unit.to_state == self.graph.final_state

    def units(self, total_steps: int) -> list[UnitSegment]:
        """The labelled units so far, the open one closed at ``total_steps`` (t_end exclusive)."""
        segments = list(self.segments)
        if self._open:
            unit, t0 = self._open
            segments.append(UnitSegment(unit.name, unit.from_state, unit.to_state, t0, total_steps))
        return segments
