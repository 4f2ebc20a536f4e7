"""``visuomotor/CompoundPush-v0``: push a block onto the centre line and into the goal, then go home.

The towel-rolling analogue of Kase et al. 2019 (sec. IV-A): a block on a 5x5 grid, relocated onto the
centre line when off it, pushed in repeated strokes into the goal, the arm back home at the end. The
arm is position controlled at 10 steps/s; each action is an absolute joint-target vector, clamped to the
joint limits and a maximum change per step before it reaches the simulated servos.
"""

from __future__ import annotations

from typing import Any, Protocol

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from visuomotor.envs.geometry import (
    DEFAULT_ARM,
    DEFAULT_TASK,
    JOINT_NAMES,
    ArmGeometry,
    TaskGeometry,
    check_shift,
)
from visuomotor.envs.kinematics import inverse_kinematics
from visuomotor.envs.names import CONDITIONS, DISTRACTOR_PARTS
from visuomotor.envs.rendering import make_renderer
from visuomotor.envs.scene import BLOCK_RGBA, TABLE_RGBA, build_scene_xml
from visuomotor.envs.task_graph import COMPOUND_PUSH_GRAPH, TaskGraph
from visuomotor.robot import UnsafeCommandError, clamp_command

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
DISTRACTOR_SHAPES: tuple[str, ...] = ("box", "cylinder", "sphere")


class StartPositions(Protocol):
    """A task's start positions: ``TaskGeometry`` or a Fetch task's ``FetchGeometry``."""

    def grid_positions(self) -> list[tuple[float, float]]: ...

    def heldout_positions(self) -> list[tuple[float, float]]: ...


def condition_positions(condition: str, task: StartPositions = DEFAULT_TASK) -> list[tuple[float, float]]:
    """Start positions of a condition: the 25 grid positions, or the held-out list for ``heldout``."""
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition {condition!r}; choose one of {list(CONDITIONS)}")
    return task.heldout_positions() if condition == "heldout" else task.grid_positions()


#: MuJoCo's warnings that it reset the simulation, and what was bad.
UNSTABLE = {
    mujoco.mjtWarning.mjWARN_BADQPOS: "positions",
    mujoco.mjtWarning.mjWARN_BADQVEL: "velocities",
    mujoco.mjtWarning.mjWARN_BADQACC: "accelerations",
}


class SimulationError(RuntimeError):
    """MuJoCo's simulation of the scene became unstable (it resets the scene when it does)."""


class CompoundPushEnv(gym.Env):
    """MuJoCo arm, block, goal and a fixed top camera; implements :class:`visuomotor.robot.Robot`.

    Observation ``{"image": uint8 [H, W, 3], "joints": float32 [5]}``; action: float32 ``[5]`` joint
    targets. ``reset(seed=S, options={"condition": C, "position": (x, y) or None})``; a disturbed
    episode's shove range can be set with ``"disturb_shift": (lo, hi)`` (default the task's).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 (gymnasium's)

    def __init__(
        self,
        render_mode: str | None = "rgb_array",
        image_size: int = 64,
        task: TaskGeometry = DEFAULT_TASK,
        arm: ArmGeometry = DEFAULT_ARM,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        if not 16 <= int(image_size) <= 256:
            raise ValueError(f"image_size must lie in [16, 256], got {image_size}")
        self.render_mode = render_mode
        self.image_size = int(image_size)
        self.task = task
        self.arm = arm
        self.task_graph: TaskGraph = COMPOUND_PUSH_GRAPH
        self.model = mujoco.MjModel.from_xml_string(build_scene_xml(task, arm))
        self.data = mujoco.MjData(self.model)
        self._renderer: mujoco.Renderer | None = None
        self._block_qpos = self.model.jnt_qposadr[self.model.joint("block").id]
        self._block_qvel = self.model.jnt_dofadr[self.model.joint("block").id]
        self._arm_qpos = np.array([self.model.jnt_qposadr[self.model.joint(n).id] for n in JOINT_NAMES])
        self._arm_qvel = np.array([self.model.jnt_dofadr[self.model.joint(n).id] for n in JOINT_NAMES])
        self._tip_site = self.model.site("tip").id
        self._table_geom = self.model.geom("table").id
        self._distractor_geoms = {s: self.model.geom(f"distractor_{s}").id for s in DISTRACTOR_SHAPES}
        self._distractor_mocap = self.model.body("distractor").mocapid[0]
        self.lower = np.asarray(arm.lower, dtype=np.float64)
        self.upper = np.asarray(arm.upper, dtype=np.float64)
        self.home = inverse_kinematics(np.asarray(task.home_tip), arm)
        n = arm.n_joints
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (self.image_size, self.image_size, 3), dtype=np.uint8),
                "joints": spaces.Box(-np.pi, np.pi, (n,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(self.lower.astype(np.float32), self.upper.astype(np.float32), dtype=np.float32)
        self.condition = "trained"
        self.position: tuple[float, float] = (0.0, 0.0)
        self._steps = 0
        self._prev_tip = np.zeros(3)
        self._disturb: dict[str, float] | None = None
        self._disturbed = False
        self._obs: dict[str, np.ndarray] | None = None

    # ----------------------------------------------------------------------------- robot interface
    @property
    def control_period(self) -> float:
        return 1.0 / self.task.control_hz

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lower.copy(), self.upper.copy()

    @property
    def max_joint_step(self) -> float:
        return self.arm.max_step

    def observe(self) -> dict[str, np.ndarray]:
        if self._obs is None:
            raise RuntimeError("observe() before reset(): call env.reset() first")
        return {k: v.copy() for k, v in self._obs.items()}

    def command(self, targets: np.ndarray) -> np.ndarray:
        safe, clamped = clamp_command(targets, self.joints(), self.lower, self.upper, self.arm.max_step)
        self._apply(safe)
        self._last_clamped = clamped
        return safe

    # ----------------------------------------------------------------------------- gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        allowed = {"condition", "position", "distractor_parts", "disturb_shift", "position_jitter", "joint_noise"}
        unknown = set(options) - allowed
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: {sorted(allowed)}")
        jitter, noise = (float(options.get(k) or 0.0) for k in ("position_jitter", "joint_noise"))
        max_jitter = self.task.centre_line_half - 0.001  # 1 mm short of the line's edge
        if not (0.0 <= jitter <= max_jitter and 0.0 <= noise <= self.task.home_tol / 4):
            raise ValueError(
                f"reset options position_jitter {jitter} (at most {max_jitter:.3f} m, so a start "
                f"keeps its side of the centre line) and joint_noise {noise} (at most {self.task.home_tol / 4} "
                "rad, so the arm starts at HOME) must be >= 0"
            )
        parts = options.get("distractor_parts") or "both"
        if parts not in DISTRACTOR_PARTS:
            raise ValueError(f"reset option distractor_parts must be one of {list(DISTRACTOR_PARTS)}, got {parts!r}")
        condition = options.get("condition") or "trained"
        positions = condition_positions(condition, self.task)
        position = options.get("position")
        if position is None:
            position = positions[int(self.np_random.integers(len(positions)))]
        px, py = (float(v) for v in position)
        if not (abs(px) <= 0.06 and -0.06 <= py <= 0.07):
            raise ValueError(f"block position {(px, py)} is outside the task area (|x| <= 6 cm, -6 <= y <= 7 cm)")
        self.condition, self.position = condition, (px, py)

        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._block_qpos : self._block_qpos + 7] = [px, py, self.task.block_half, 1, 0, 0, 0]
        self.data.qpos[self._arm_qpos] = self.home
        self.data.ctrl[:] = self.home
        self._set_appearance(parts)
        self._disturbed = False
        self._disturb = None
        if condition == "disturbed":
            lo, hi = self.task.disturb_after
            slo, shi = check_shift(options.get("disturb_shift") or self.task.disturb_shift)
            self._disturb = {
                "after": float(self.np_random.uniform(lo, hi)),
                "shift": float(self.np_random.uniform(slo, shi)) * float(self.np_random.choice([-1.0, 1.0])),
                "y0": py,
            }
        if jitter > 0 or noise > 0:  # this episode's own variation of its start, drawn from its seed
            shift = self.np_random.uniform(-jitter, jitter, 2) if jitter > 0 else np.zeros(2)
            self.data.qpos[self._block_qpos : self._block_qpos + 2] = [px + shift[0], py + shift[1]]
            if self._disturb is not None:
                self._disturb["y0"] = py + float(shift[1])
            if noise > 0:
                q = self.home + np.clip(self.np_random.normal(0.0, noise, len(self.home)), -2 * noise, 2 * noise)
                self.data.qpos[self._arm_qpos] = q
                self.data.ctrl[:] = q
        mujoco.mj_forward(self.model, self.data)
        self._steps = 0
        self._prev_tip = self.tip().copy()
        self._last_clamped = False
        self._obs = self._make_obs()
        return self.observe(), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("step() before reset(): call env.reset() first")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.arm.n_joints,):
            raise UnsafeCommandError(f"action has shape {action.shape}, expected ({self.arm.n_joints},)")
        self.command(action)
        info = self._info()
        terminated = bool(info["is_success"])
        return self.observe(), float(terminated), terminated, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ----------------------------------------------------------------------------- simulator state
    def joints(self) -> np.ndarray:
        """Measured joint angles ``[5]`` (float64)."""
        return self.data.qpos[self._arm_qpos].copy()

    def tip(self) -> np.ndarray:
        """Paddle centre ``[3]`` in the table frame."""
        return self.data.site_xpos[self._tip_site].copy()

    def block_pose(self) -> np.ndarray:
        """Block ``[x, y, z, qw, qx, qy, qz]`` in the table frame."""
        return self.data.qpos[self._block_qpos : self._block_qpos + 7].copy()

    def get_state(self) -> np.ndarray:
        """Full physics state (float64), enough with the reset seed and options to re-render a frame."""
        state = np.empty(mujoco.mj_stateSize(self.model, STATE_SPEC))
        mujoco.mj_getState(self.model, self.data, state, STATE_SPEC)
        return state

    def set_state(self, state: np.ndarray) -> None:
        expected = mujoco.mj_stateSize(self.model, STATE_SPEC)
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (expected,):
            raise ValueError(f"state has shape {state.shape}, this scene's state has ({expected},)")
        mujoco.mj_setState(self.model, self.data, state, STATE_SPEC)
        # The physics state holds no set point: the servos hold the arm where the state puts it (not where
        # the reset left their targets), so a run goes on from the state without a jump.
        self.data.ctrl[:] = self.data.qpos[self._arm_qpos]
        mujoco.mj_forward(self.model, self.data)
        self._prev_tip = self.tip().copy()
        self._obs = self._make_obs()

    @property
    def disturbed(self) -> bool:
        """Whether this episode's sideways shove has happened."""
        return self._disturbed

    def attractor(self, at_rest: bool = True) -> str | None:
        """Which attractor state the arm rests in now (``HOME``, ``AT_BLOCK``, ``READY``), else ``None``.

        HOME: every joint within ``home_tol`` of HOME. READY: paddle low and at rest, on the centre line,
        just behind the block (which may have been knocked off the line). AT_BLOCK: paddle low and at
        rest beside an off-line block, on its outer side (where relocation pushes from). With
        ``at_rest=False`` the pose alone decides (an arm passing through a state's pose without stopping).
        """
        t = self.task
        if np.max(np.abs(self.joints() - self.home)) <= t.home_tol:
            return "HOME"
        tip = self.tip()
        if tip[2] > t.tip_low_z + 0.015 or (at_rest and np.linalg.norm(tip - self._prev_tip) > 0.002):
            return None
        bx, by = self.block_pose()[:2]
        reach = t.block_half + self.arm.paddle_half
        gap_y = (by - reach) - tip[1]
        if abs(tip[0]) <= 0.015 and -0.003 <= gap_y <= 0.03:
            return "READY"
        if not t.on_line(bx) and abs(tip[1] - by) <= 0.012:
            side = np.sign(bx)
            gap_x = side * (tip[0] - bx) - reach
            if -0.003 <= gap_x <= 0.02:
                return "AT_BLOCK"
        return None

    # ----------------------------------------------------------------------------- internals
    def _apply(self, target: np.ndarray) -> None:
        start = self.data.ctrl.copy()
        self._prev_tip = self.tip().copy()
        n = self.task.substeps
        for k in range(1, n + 1):
            # Ramp the set point over the first half of the period (as a position controller interpolates),
            # so the joints settle on the target by the end of it: the next measured joints match the command.
            self.data.ctrl[:] = start + (target - start) * min(1.0, 2.0 * k / n)
            mujoco.mj_step(self.model, self.data)
        for kind in UNSTABLE:  # MuJoCo then resets the scene itself and writes only to MUJOCO_LOG.TXT
            bad = self.data.warning[kind]
            if bad.number:
                raise SimulationError(
                    f"the simulation went unstable (MuJoCo: NaN or huge {UNSTABLE[kind]} at degree of freedom "
                    f"{bad.lastinfo}, step {self._steps}) and MuJoCo reset the scene; the episode cannot go on. "
                    "A scene edit (friction, masses, gains) or a state set from outside is the usual cause"
                )
        # mj_step leaves positions of bodies one substep stale; the camera and the tip must be current.
        mujoco.mj_forward(self.model, self.data)
        self._steps += 1
        self._maybe_disturb()
        self._obs = self._make_obs()

    def _maybe_disturb(self) -> None:
        d = self._disturb
        if d is None or self._disturbed:
            return
        bx, by = self.block_pose()[:2]
        if abs(bx) <= 0.01 and by - d["y0"] >= d["after"]:
            a = self._block_qpos
            self.data.qpos[a] += d["shift"]
            self.data.qvel[self._block_qvel : self._block_qvel + 6] = 0.0
            mujoco.mj_forward(self.model, self.data)
            self._disturbed = True

    def _set_appearance(self, parts: str = "both") -> None:
        m = self.model
        m.geom_rgba[self._table_geom] = TABLE_RGBA
        for gid in self._distractor_geoms.values():
            m.geom_rgba[gid] = (0, 0, 0, 0)
        self.data.mocap_pos[self._distractor_mocap] = (0.3, 0.3, 0.0)
        if self.condition != "distractor":
            return
        rng = self.np_random
        shape = DISTRACTOR_SHAPES[int(rng.integers(len(DISTRACTOR_SHAPES)))]
        use_block_colour = rng.uniform() < 0.3 and shape != "box"  # the block's colour, on another shape
        rgba = BLOCK_RGBA if use_block_colour else (*rng.uniform(0.05, 0.95, size=3), 1.0)
        side = float(rng.choice([-1.0, 1.0]))
        x = side * float(rng.uniform(0.095, 0.125))
        y = float(rng.uniform(-0.08, 0.12))
        table = (*np.clip(np.asarray(TABLE_RGBA[:3]) + rng.uniform(-0.1, 0.1, 3), 0, 1), 1.0)
        # Every draw is made whichever parts are shown, so "object" and "table" are parts of one scene.
        if parts in ("both", "object"):
            m.geom_rgba[self._distractor_geoms[shape]] = rgba
            self.data.mocap_pos[self._distractor_mocap] = (x, y, 0.016)
        if parts in ("both", "table"):
            m.geom_rgba[self._table_geom] = table

    def _render(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = make_renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera="top")
        return self._renderer.render().copy()

    def _make_obs(self) -> dict[str, np.ndarray]:
        return {"image": self._render(), "joints": self.joints().astype(np.float32)}

    def _info(self) -> dict[str, Any]:
        pose = self.block_pose()
        in_goal = self.task.in_goal(pose[0], pose[1])
        attractor = self.attractor()
        return {
            "block_pose": pose,
            "attractor": attractor,
            "in_goal": bool(in_goal),
            "is_success": bool(in_goal and attractor == "HOME"),
            "clamped": bool(self._last_clamped),
            "tip": self.tip(),
            "condition": self.condition,
            "position": self.position,
            "disturbed": self._disturbed,
        }
