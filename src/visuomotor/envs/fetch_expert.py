"""The scripted demonstrators of the Fetch tasks: waypoints per unit of the task's graph, followed with Fetch's
Cartesian displacement action, noise in the waypoints and their timing so that demos differ."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from visuomotor.envs.fetch import FetchPickPlaceEnv, FetchPushEnv, FetchTaskEnv
from visuomotor.envs.task_graph import UnitLabels, UnitSegment

#: One step of the plan: the grip site's target (table frame, m) and the finger command (+1 open, -1 close).
Step = tuple[np.ndarray, float]
OPEN, CLOSE = 1.0, -1.0
#: Fetch moves its gripper by ``action * 5 cm`` per step.
STEP_M = 0.05


@dataclass
class FetchExpertConfig:
    #: Waypoint noise (std, m) and the spread of each move's duration (share of it).
    waypoint_sigma: float = 0.002
    timing_spread: float = 0.2
    #: Steps of a move of 10 cm, and of holding still at the end of a unit.
    steps_per_10cm: int = 8
    hold_steps: int = 3
    #: Steps the fingers take to close on the block or to open.
    grip_steps: int = 8
    #: Push: steps per 10 cm of a stroke (slow enough that the block slides ahead of the fingers).
    push_steps_per_10cm: int = 16


@dataclass
class _Waypoints:
    """``act()`` returns Fetch's next action ``[dx, dy, dz, fingers]``; ``units()`` labels the episode. A
    task's expert names the next unit (:meth:`_next_unit`) and plans it (``_plan_<unit>``)."""

    #: ``act`` gives Fetch's displacement commands, not the next proprioceptive state (Policy).
    predicts = "command"

    env: FetchTaskEnv
    seed: int = 0
    config: FetchExpertConfig = field(default_factory=FetchExpertConfig)

    def __post_init__(self) -> None:
        self.reset(self.seed)

    def reset(self, seed: int) -> None:
        """Start a new episode (after ``env.reset``); the noise comes from ``seed``."""
        self.rng = np.random.default_rng([int(seed), 4099])
        self.labels = UnitLabels(self.env.task_graph, self.env.task_graph.start_state)
        self._queue: list[Step] = []
        self._phases: list[Callable[[], list[Step]]] = []
        self._fingers = OPEN
        self._target: np.ndarray | None = None

    @property
    def current_unit(self) -> str | None:
        return self.labels.current

    def act(self, observation: dict | None = None) -> np.ndarray:
        """The next action; the observation is unused (the expert reads the simulator)."""
        while not self._queue:
            if self._phases:
                self._queue = self._phases.pop(0)()
                continue
            self.labels.close_unit()
            if self.labels.done:
                self._queue = [(self.env.gripper(), self._fingers)]
                break
            self._start_next_unit()
        target, fingers = self._queue.pop(0)
        self._target, self._fingers = target, fingers
        self.labels.t += 1
        move = np.clip((target - self.env.gripper()) / STEP_M, -1.0, 1.0)
        return np.append(move, fingers).astype(np.float32)

    def units(self, total_steps: int) -> list[UnitSegment]:
        """The labelled units so far, the open one closed at ``total_steps`` (t_end exclusive)."""
        return self.labels.units(total_steps)

    # ------------------------------------------------------------------ the state machine
    def _start_next_unit(self) -> None:
        name = self._next_unit(self.labels.state)
        self.labels.open_unit(name)
        self._phases = getattr(self, f"_plan_{name}")()

    def _next_unit(self, state: str) -> str:
        raise NotImplementedError

    # ------------------------------------------------------------------ motions
    def _move(self, goal: np.ndarray, fingers: float, noise: bool = True, per_10cm: int | None = None) -> list[Step]:
        """A minimum-jerk path from the gripper to ``goal`` (jittered by a few mm when ``noise``)."""
        c = self.config
        start = self.env.gripper()
        if noise:
            goal = goal + np.append(self.rng.normal(0.0, c.waypoint_sigma, 2), 0.0)
        n = max(3, round(np.linalg.norm(goal - start) / 0.1 * (per_10cm or c.steps_per_10cm)))
        n = max(3, round(n * (1.0 + self.rng.uniform(-c.timing_spread, c.timing_spread))))
        tau = np.arange(1, n + 1) / n
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        return [(start + si * (goal - start), fingers) for si in s]

    def _grip(self, fingers: float) -> list[Step]:
        here = self.env.gripper()
        return [(here, fingers)] * self.config.grip_steps

    def _hold(self) -> list[Step]:
        here = self.env.gripper() if self._target is None else self._target
        return [(here, self._fingers)] * self.config.hold_steps


@dataclass
class FetchExpert(_Waypoints):
    """The expert of ``fetch-pick-place``."""

    env: FetchPickPlaceEnv

    def _next_unit(self, state: str) -> str:
        return {
            "HOME": "approach",
            "ABOVE_BLOCK": "grasp",
            "GRASPED": "transport" if self.env.holding() else "regrasp",
            "AT_GOAL": "place",
            "PLACED": "retreat",
        }[state]

    def _above_block(self) -> np.ndarray:
        b = self.env.block_pose()[:3]
        return np.array([b[0], b[1], self.env.task.lift])

    def _above_goal(self) -> np.ndarray:
        g = self.env.goal()
        return np.array([g[0], g[1], self.env.task.lift])

    def _plan_approach(self) -> list[Callable[[], list[Step]]]:
        return [lambda: self._move(self._above_block(), OPEN), self._hold]

    def _plan_regrasp(self) -> list[Callable[[], list[Step]]]:
        return [lambda: self._move(self._above_block(), OPEN), self._hold]

    def _plan_grasp(self) -> list[Callable[[], list[Step]]]:
        def down() -> list[Step]:
            b = self.env.block_pose()[:3]
            return self._move(np.array([b[0], b[1], 0.0]), OPEN, noise=False)

        return [
            down,
            lambda: self._grip(CLOSE),
            lambda: self._move(self.env.gripper() * [1, 1, 0] + [0, 0, self.env.task.lift], CLOSE, noise=False),
            self._hold,
        ]

    def _plan_transport(self) -> list[Callable[[], list[Step]]]:
        return [lambda: self._move(self._above_goal(), CLOSE), self._hold]

    def _plan_place(self) -> list[Callable[[], list[Step]]]:
        g = self.env.goal()
        return [
            lambda: self._move(np.array([g[0], g[1], 0.01]), CLOSE, noise=False),
            lambda: self._grip(OPEN),
            lambda: self._move(self._above_goal(), OPEN, noise=False),
            self._hold,
        ]

    def _plan_retreat(self) -> list[Callable[[], list[Step]]]:
        return [lambda: self._move(self.env.home.copy(), OPEN, noise=False), self._hold]


@dataclass
class FetchPushExpert(_Waypoints):
    """The expert of ``fetch-push``: the fingers closed (Fetch ignores their command there), pushes slow
    enough that the block slides ahead of them."""

    env: FetchPushEnv

    def _next_unit(self, state: str) -> str:
        return {
            "HOME": "approach",
            "BEHIND_BLOCK": "push",
            "PUSHED": "retreat" if self.env.in_goal() else "realign",
        }[state]

    def _over(self, xy: np.ndarray) -> np.ndarray:
        return np.array([xy[0], xy[1], self.env.task.lift])

    def _up(self) -> list[Step]:
        return self._move(self._over(self.env.gripper()[:2]), CLOSE, noise=False)

    def _plan_approach(self) -> list[Callable[[], list[Step]]]:
        # Up first: the gripper starts (and a push ends) at the block's height.
        return [
            self._up,
            lambda: self._move(self._over(self.env.behind_block()[:2]), CLOSE),
            lambda: self._move(self.env.behind_block(), CLOSE, noise=False),
            self._hold,
        ]

    def _plan_realign(self) -> list[Callable[[], list[Step]]]:
        return self._plan_approach()

    def _plan_push(self) -> list[Callable[[], list[Step]]]:
        def stroke() -> list[Step]:
            t = self.env.task
            xy = self.env.goal()[:2] - t.contact * self.env.push_direction()
            return self._move(np.array([xy[0], xy[1], t.push_height]), CLOSE, False, self.config.push_steps_per_10cm)

        return [stroke, self._hold]

    def _plan_retreat(self) -> list[Callable[[], list[Step]]]:
        return [self._up, lambda: self._move(self.env.home.copy(), CLOSE, noise=False), self._hold]
