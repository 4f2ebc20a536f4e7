"""Scripted expert for ``compound-push``: one waypoint controller per unit, chained by a state machine.

Each unit is a list of phases (Cartesian straight lines with a minimum-jerk time profile, turned into
joint targets by analytic inverse kinematics, then a short hold in the attractor posture). A phase is
planned only when it starts, from what the simulator knows at that moment, so a shoved block is seen.
Timing and waypoints carry noise so that demonstrations differ like a person's teleoperation does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from visuomotor.envs.compound_push import CompoundPushEnv
from visuomotor.envs.kinematics import forward_kinematics, inverse_kinematics
from visuomotor.envs.task_graph import UnitLabels, UnitSegment


class ExpertPlanningError(RuntimeError):
    """The expert cannot plan its next move from the present state (e.g. a posture it would never be in)."""


@dataclass(frozen=True)
class ExpertConfig:
    """Speeds are mean tip displacements per control step (m); joint moves are capped per step (rad)."""

    noise: bool = True
    transit_speed: float = 0.010
    contact_speed: float = 0.005
    push_speed: float = 0.004
    max_joint_rate: float = 0.10
    time_jitter: tuple[float, float] = (0.85, 1.2)
    waypoint_sigma: float = 0.0015
    hold_steps: tuple[int, int] = (2, 4)
    stroke_range: tuple[float, float] = (0.042, 0.048)
    #: Beyond this |x| (m) a block at READY counts as knocked off the line and needs ``recover``.
    off_line: float = 0.01
    #: A stroke that reaches the goal is lengthened so that the block stops at least this far (m) inside
    #: it, as a person pushes an object well into a target rather than onto its edge. Without it 10% of
    #: the demonstrations ended within 0.6 cm of the goal's edge, and a policy's slightly short last
    #: stroke (a few mm) left the block outside (docs/policy.md).
    goal_margin: float = 0.01
    #: The time jitter of a push stroke's advance (its duration's factor, lo and hi); None: ``time_jitter``.
    #: (1, 1) gives every stroke of a length one duration, so a network can end it on its own clock.
    push_time_jitter: tuple[float, float] | None = None
    #: How far (m) the paddle backs off after a stroke; None: the task's standoff (8 mm), where the
    #: ``READY`` pose after a stroke looks like the stroke's end. 0.02 sets the two apart.
    back_off: float | None = None

    def __post_init__(self) -> None:
        for name in ("transit_speed", "contact_speed", "push_speed", "max_joint_rate"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ExpertConfig.{name} must be positive, got {getattr(self, name)}")
        if self.push_time_jitter is not None and not 0 < self.push_time_jitter[0] <= self.push_time_jitter[1]:
            raise ValueError(f"ExpertConfig.push_time_jitter must be (lo > 0, hi >= lo), got {self.push_time_jitter}")
        if self.back_off is not None and not 0 < self.back_off < 0.05:
            raise ValueError(f"ExpertConfig.back_off must lie in (0, 0.05) m, got {self.back_off}")
        if self.hold_steps[0] < 1 or self.hold_steps[1] < self.hold_steps[0]:
            raise ValueError(f"ExpertConfig.hold_steps must be (lo >= 1, hi >= lo), got {self.hold_steps}")


Phase = Callable[[], list[np.ndarray]]


def min_jerk(n: int) -> np.ndarray:
    """Minimum-jerk progress ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` at ``tau = 1/n ... 1``."""
    tau = np.arange(1, n + 1) / n
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


@dataclass
class ScriptedExpert:
    """The demonstrator. ``act()`` returns the next joint-target command; ``segments`` labels units."""

    env: CompoundPushEnv
    seed: int = 0
    config: ExpertConfig = field(default_factory=ExpertConfig)

    def __post_init__(self) -> None:
        self.reset(self.seed)

    def reset(self, seed: int) -> None:
        """Start a new episode (call after ``env.reset``); the expert's noise comes from ``seed``."""
        self.rng = np.random.default_rng([int(seed), 7919])
        self._begin(self.env.task_graph.start_state, align=False)

    def take_over(self, state: str) -> None:
        """Continue an episode someone else drove so far: plan from the arm's present joints, as if the
        episode had just arrived in attractor ``state``; units are counted from this step on. Someone
        else's posture need not be the expert's (its wrist keeps the paddle level, its last joint follows
        the first), so the first unit starts by moving there in joint space."""
        if state not in self.env.task_graph.states:
            states = list(self.env.task_graph.states)
            raise ValueError(f"take_over: unknown state {state!r}; the task's states: {states}")
        self._begin(state, align=True)

    def _begin(self, state: str, align: bool) -> None:
        """Plan afresh from attractor ``state`` and the arm's measured joints, no unit open."""
        self.labels = UnitLabels(self.env.task_graph, state)
        self._q_cmd = self.env.joints()
        self._queue: list[np.ndarray] = []
        self._phases: list[Phase] = []
        self._aborted = False
        self._align = align

    @property
    def current_unit(self) -> str | None:
        return self.labels.current

    def act(self, observation: dict | None = None) -> np.ndarray:
        """Next absolute joint targets ``[5]``; the observation is unused (the expert reads the simulator)."""
        self._watch_for_shove()
        while not self._queue:
            if self._phases:
                self._queue = self._phases.pop(0)()
                continue
            self.labels.close_unit()
            if self.labels.done:
                self._queue = [self._q_cmd.copy()]
                break
            self._start_next_unit()
        q = self._queue.pop(0)
        self._q_cmd = q
        self.labels.t += 1
        return q.astype(np.float32)

    def units(self, total_steps: int) -> list[UnitSegment]:
        """The labelled units so far, the open one closed at ``total_steps`` (t_end exclusive)."""
        return self.labels.units(total_steps)

    # ------------------------------------------------------------------ the state machine
    def _start_next_unit(self) -> None:
        env, task = self.env, self.env.task
        bx, by = env.block_pose()[:2]
        if self.labels.state == "HOME":
            name = "approach" if task.on_line(bx) else "approach_relocate"
        elif self.labels.state == "AT_BLOCK":
            name = "relocate"
        elif task.in_goal(bx, by):
            name = "finish"
        elif abs(bx) > self.config.off_line:
            name = "recover"
        else:
            name = "push"
        self.labels.open_unit(name)
        self._aborted = False
        self._phases = getattr(self, f"_plan_{name}")()
        if self._align:
            self._phases.insert(0, self._align_posture)
            self._align = False

    def _watch_for_shove(self) -> None:
        """Abort a push whose block was knocked off the line: back off and stop in READY."""
        if self.current_unit != "push" or self._aborted:
            return
        if abs(self.env.block_pose()[0]) > self.config.off_line:
            self._aborted = True
            self._queue = []
            self._phases = [lambda: self._line(self._tip_cmd() - np.array([0.0, 0.012, 0.0]), "contact"), self._hold]

    # ------------------------------------------------------------------ units
    def _plan_approach(self) -> list[Phase]:
        return [
            lambda: self._line(self._above(self._ready_point()), "transit"),
            lambda: self._line(self._ready_point(), "contact"),
            self._hold,
        ]

    def _plan_approach_relocate(self) -> list[Phase]:
        return [
            lambda: self._line(self._above(self._side_point()), "transit"),
            lambda: self._line(self._side_point(), "contact"),
            self._hold,
        ]

    def _plan_relocate(self) -> list[Phase]:
        reach = self._reach()
        side = float(np.sign(self.env.block_pose()[0]))

        def slide() -> list[np.ndarray]:
            tip = self._tip_cmd()
            return self._line(np.array([side * reach + self._jitter(0.001), tip[1], tip[2]]), "contact")

        def back_off() -> list[np.ndarray]:
            return self._line(self._tip_cmd() + np.array([side * self.env.task.standoff, 0, 0]), "contact")

        return [
            slide,
            back_off,
            lambda: self._line(self._above(self._tip_cmd(), jitter=False), "transit"),
            lambda: self._line(self._above(self._ready_point()), "transit"),
            lambda: self._line(self._ready_point(), "contact"),
            self._hold,
        ]

    def _plan_push(self) -> list[Phase]:
        stroke = float(self.rng.uniform(*self.config.stroke_range)) if self.config.noise else 0.045

        def forward() -> list[np.ndarray]:
            tip = self._tip_cmd()
            bx, by = self.env.block_pose()[:2]
            gap = (by - self._reach()) - tip[1]
            goal_y = self.env.task.goal_min_y
            length = stroke if by + stroke < goal_y else max(stroke, goal_y + self.config.goal_margin - by)
            return self._line(np.array([bx, tip[1] + gap + length, tip[2]]), "push", self.config.push_time_jitter)

        def back_off() -> list[np.ndarray]:
            distance = self.env.task.standoff if self.config.back_off is None else self.config.back_off
            return self._line(self._tip_cmd() - np.array([0, distance, 0]), "contact")

        return [forward, back_off, self._hold]

    def _plan_recover(self) -> list[Phase]:
        return [
            lambda: self._line(self._above(self._tip_cmd(), jitter=False), "transit"),
            lambda: self._line(self._above(self._side_point()), "transit"),
            lambda: self._line(self._side_point(), "contact"),
            self._hold,
        ]

    def _plan_finish(self) -> list[Phase]:
        return [
            lambda: self._line(self._tip_cmd() - np.array([0, 0.015, 0]), "contact"),
            lambda: self._line(self._above(self._tip_cmd(), jitter=False), "transit"),
            lambda: self._joint_move(self.env.home),
            self._hold,
        ]

    # ------------------------------------------------------------------ waypoints
    def _reach(self) -> float:
        return self.env.task.block_half + self.env.arm.paddle_half

    def _tip_cmd(self) -> np.ndarray:
        return forward_kinematics(self._q_cmd, self.env.arm)

    def _jitter(self, sigma: float) -> float:
        if not self.config.noise:
            return 0.0
        return float(np.clip(self.rng.normal(0.0, sigma), -2 * sigma, 2 * sigma))

    def _ready_point(self) -> np.ndarray:
        """Paddle just behind the block, on its centre line (the READY attractor)."""
        t = self.env.task
        bx, by = self.env.block_pose()[:2]
        gap = t.standoff + self._jitter(0.001)
        return np.array([bx, by - self._reach() - gap, t.tip_low_z])

    def _side_point(self) -> np.ndarray:
        """Paddle beside an off-line block, on its outer side (the AT_BLOCK attractor)."""
        t = self.env.task
        bx, by = self.env.block_pose()[:2]
        side = float(np.sign(bx))
        gap = t.standoff + self._jitter(0.001)
        return np.array([bx + side * (self._reach() + gap), by + self._jitter(0.001), t.tip_low_z])

    def _above(self, p: np.ndarray, jitter: bool = True) -> np.ndarray:
        s = self.config.waypoint_sigma if jitter else 0.0
        return np.array(
            [
                p[0] + self._jitter(s) if s else p[0],
                p[1] + self._jitter(s) if s else p[1],
                self.env.task.tip_transit_z + (self._jitter(2 * s) if s else 0.0),
            ]
        )

    # ------------------------------------------------------------------ trajectories
    def _steps_for(self, distance: float, speed: float, jitter_range: tuple[float, float] | None = None) -> int:
        jitter = self.rng.uniform(*(jitter_range or self.config.time_jitter)) if self.config.noise else 1.0
        return max(2, math.ceil(distance / speed * jitter))

    def _line(self, target: np.ndarray, kind: str, jitter_range: tuple[float, float] | None = None) -> list[np.ndarray]:
        """Straight tip line from the last command to ``target`` with a minimum-jerk profile; its duration's
        jitter from ``jitter_range`` (default: ``time_jitter``)."""
        speed = {
            "transit": self.config.transit_speed,
            "contact": self.config.contact_speed,
            "push": self.config.push_speed,
        }[kind]
        start = self._tip_cmd()
        n = self._steps_for(float(np.linalg.norm(target - start)), speed, jitter_range)
        for attempt in range(40):  # 1.3^40: a line that still jumps is not a matter of its duration
            qs = [inverse_kinematics(start + (target - start) * s, self.env.arm) for s in min_jerk(n)]
            steps = np.abs(np.diff(np.vstack([self._q_cmd, *qs]), axis=0))
            if steps.max() <= self.config.max_joint_rate:
                return qs
            # However slow the line, its first step tends to the start's own IK posture: when that is a
            # jump from the last command, longer lines cannot help (the search would spin for seconds).
            if attempt == 0 and np.abs(inverse_kinematics(start, self.env.arm) - self._q_cmd).max() > (
                self.config.max_joint_rate
            ):
                break
            n = math.ceil(n * 1.3)
        raise ExpertPlanningError(
            f"no line from tip {np.round(start, 4).tolist()} to {np.round(target, 4).tolist()} keeps joint "
            f"steps under {self.config.max_joint_rate} rad (the first step jumps {steps[0].max():.3f} rad)"
        )

    def _align_posture(self) -> list[np.ndarray]:
        """Joint move to the expert's own posture for the present tip (none when already there)."""
        q = inverse_kinematics(self._tip_cmd(), self.env.arm)
        if np.max(np.abs(q - self._q_cmd)) < 1e-3:
            return []
        return self._joint_move(q)

    def _joint_move(self, q_target: np.ndarray) -> list[np.ndarray]:
        start = self._q_cmd.copy()
        n = self._steps_for(float(np.abs(q_target - start).max()), self.config.max_joint_rate * 0.5)
        return [start + (q_target - start) * s for s in min_jerk(n)]

    def _hold(self) -> list[np.ndarray]:
        lo, hi = self.config.hold_steps
        k = int(self.rng.integers(lo, hi + 1)) if self.config.noise else lo
        return [self._q_cmd.copy() for _ in range(k)]
