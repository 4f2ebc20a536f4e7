"""Gymnasium's ``Pusher-v5`` and ``Reacher-v5`` as trajectory-optimisation tasks (METHODS B2).

The environments are used as they are (``gymnasium.make``); this module only reads their MuJoCo state,
places the object (Pusher) or target (Reacher) at a fixed *initial condition* perturbed by up to 2 cm
each rollout, clamps every torque to the action limits and renders 64x64 top-down images with shadows
and reflections off.

State vectors (``--state``), every part in SI units:

- ``oracle``: joints, joint velocities, tip position and velocity, object (Reacher: target) position
  and velocity;
- ``vision``: as ``oracle`` with the object replaced by the kept feature points of a spatial encoder
  and their Kalman-filtered velocities (:mod:`visuomotor.rl.vision`);
- ``blind``: joints, joint velocities, tip position and velocity.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

import gymnasium as gym
import mujoco
import numpy as np

State = Literal["oracle", "vision", "blind"]
STATES: tuple[str, ...] = get_args(State)

#: Top-down cameras that frame arm, object and goal (the defaults are too far: the object is ~2 px).
CAMERAS: dict[str, dict[str, Any]] = {
    # Over the workspace (the conditions, the goal and the push): the object ~11 px across at 64x64, the
    # gripper and forearm in view, the shoulder not (farther, no feature point followed the object).
    "Pusher-v5": {
        "trackbodyid": -1,
        "distance": 0.7,
        "elevation": -90.0,
        "azimuth": 90.0,
        "lookat": (0.45, -0.2, -0.3),
    },
    "Reacher-v5": {"trackbodyid": -1, "distance": 0.75, "elevation": -90.0, "azimuth": 90.0, "lookat": (0.0, 0.0, 0.0)},
}


@dataclass(frozen=True)
class TaskSpec:
    """What differs between the two environments."""

    env_id: str
    arm_joints: int
    tip_body: str
    object_body: str
    goal_xy: tuple[float, float] | None
    conditions: tuple[tuple[float, float], ...]
    tip_dims: int
    horizon: int
    #: Held-out object (target) positions for testing generalisation: the midpoints of neighbouring
    #: conditions (Pusher 3.5-5 cm from the nearest, Reacher 7-11 cm), never an initial condition of
    #: training (``run.evaluate_unseen``).
    unseen: tuple[tuple[float, float], ...] = ()


SPECS: dict[str, TaskSpec] = {
    # Object start positions (world x, y), 14-16 cm from the goal. Pusher's object is light and damped
    # and its contacts soft: a steady push moves it at most ~5 cm/s, so within the 100-step (5 s)
    # episode an object much farther away cannot reach the goal (docs/rl.md).
    "Pusher-v5": TaskSpec(
        "Pusher-v5",
        7,
        "tips_arm",
        "object",
        (0.45, -0.05),
        ((0.50, -0.20), (0.40, -0.20), (0.55, -0.15), (0.35, -0.15)),
        3,
        100,
        ((0.45, -0.20), (0.525, -0.175), (0.375, -0.175)),
    ),
    # Target positions (world x, y) within the 2-link arm's reach.
    "Reacher-v5": TaskSpec(
        "Reacher-v5",
        2,
        "fingertip",
        "target",
        None,
        ((0.12, 0.10), (-0.10, 0.12), (0.05, -0.15), (0.15, -0.05)),
        2,
        50,
        ((0.01, 0.11), (0.10, -0.10), (0.135, 0.025)),
    ),
}


@dataclass
class Rollout:
    """One rollout: states ``X [T, dx]``, clamped torques ``U [T, du]``, object/tip/goal positions per
    step (world xy), optional images ``[T, H, W, 3]``."""

    X: np.ndarray
    U: np.ndarray
    object_xy: np.ndarray
    tip: np.ndarray
    goal_xy: np.ndarray
    condition: int
    offset: np.ndarray
    images: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def final_distance(self) -> float:
        """Object (Pusher) or tip (Reacher) to goal at the last step, metres."""
        return float(np.linalg.norm(self.object_xy[-1] - self.goal_xy))


class GymTask:
    """One Gymnasium environment, its initial conditions and its state vector."""

    def __init__(self, env_id: str, image_size: int = 64, render: bool = False) -> None:
        if env_id not in SPECS:
            raise ValueError(f"unknown environment {env_id!r}; available: {sorted(SPECS)}")
        self.spec = SPECS[env_id]
        cam = {k: (np.array(v) if isinstance(v, tuple) else v) for k, v in CAMERAS[env_id].items()}
        kwargs: dict[str, Any] = {"default_camera_config": cam}
        if render:
            kwargs.update(render_mode="rgb_array", width=image_size, height=image_size)
        self.env = gym.make(env_id, **kwargs)
        self.base: Any = cast(Any, self.env.unwrapped)  # Gymnasium's MuJoCo env: model, data, dt, set_state
        self.model, self.data = self.base.model, self.base.data
        self.model.vis.quality.shadowsize = 0
        self._viewer_ready = False
        self.dt = float(self.base.dt)
        self.tip_id = self.model.body(self.spec.tip_body).id
        self.obj_id = self.model.body(self.spec.object_body).id
        space: Any = self.env.action_space  # a Box
        self.u_low, self.u_high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.du = int(space.shape[0])
        self.rendering = render

    # ------------------------------------------------------------------ geometry
    @property
    def n_conditions(self) -> int:
        return len(self.spec.conditions)

    def goal_xy(self, condition: int, offset: np.ndarray) -> np.ndarray:
        """Pusher: the fixed goal; Reacher: the (perturbed) target the tip must reach."""
        if self.spec.goal_xy is not None:
            return np.asarray(self.spec.goal_xy, dtype=np.float64)
        return np.asarray(self.spec.conditions[condition]) + offset

    def tip(self) -> np.ndarray:
        return self.data.xpos[self.tip_id][: self.spec.tip_dims].astype(np.float64).copy()

    def object_xy(self) -> np.ndarray:
        return self.data.xpos[self.obj_id][:2].astype(np.float64).copy()

    # ------------------------------------------------------------------ episodes
    def reset(self, condition: int, offset: np.ndarray, seed: int) -> None:
        """Reset the env, put the arm at rest in its zero posture and the object (target) at
        ``conditions[condition] + offset``."""
        self.env.reset(seed=seed)
        qpos = self.data.qpos.copy()
        qvel = np.zeros_like(self.data.qvel)
        qpos[: self.spec.arm_joints] = 0.0
        xy = np.asarray(self.spec.conditions[condition]) + offset
        if self.spec.env_id == "Pusher-v5":
            # qpos[7] slides the object along world y, qpos[8] along world x, relative to its body pos.
            body = self.model.body_pos[self.obj_id]
            qpos[7], qpos[8] = xy[1] - body[1], xy[0] - body[0]
            qpos[9:11] = 0.0
        else:
            qpos[2:4] = xy
        self.base.set_state(qpos, qvel)

    def step(self, u: np.ndarray) -> np.ndarray:
        """Send a torque (clamped to the action limits); returns the torque actually sent."""
        u = np.clip(np.asarray(u, dtype=np.float64), self.u_low, self.u_high)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"non-finite torque {u}; the env was not stepped")
        self.env.step(u.astype(np.float32))
        return u

    def render(self) -> np.ndarray:
        img = self.env.render()
        if not self._viewer_ready:  # shadows/reflections off on Gymnasium's own viewer, then re-render
            viewer = self.base.mujoco_renderer._get_viewer("rgb_array")
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            self._viewer_ready = True
            img = self.env.render()
        return np.asarray(img)

    def proprio(self) -> np.ndarray:
        """Joints and joint velocities of the arm."""
        n = self.spec.arm_joints
        return np.concatenate([self.data.qpos[:n], self.data.qvel[:n]]).astype(np.float64)

    def object_velocity(self) -> np.ndarray:
        if self.spec.env_id == "Pusher-v5":
            return np.array([self.data.qvel[8], self.data.qvel[7]], dtype=np.float64)
        return np.zeros(2)

    def close(self) -> None:
        self.env.close()

    # ------------------------------------------------------------------ initial controller
    def joint_target(
        self,
        tip_xyz: np.ndarray,
        forward: np.ndarray | None = None,
        iterations: int = 200,
        damping: float = 1e-2,
    ) -> np.ndarray:
        """Damped-least-squares inverse kinematics of the tip (on a scratch copy of the model state).

        With ``forward`` (a world direction) the tip body's local x axis — the open side of Pusher's
        gripper, where the palm pushes — is turned towards it and its local z axis to the vertical, so
        the palm lies flat and the two fingers straddle the object at its height (with the x axis alone
        the palm could stand upright, its lower end on the table, and the tip not come down to the
        object).
        """
        n = self.spec.arm_joints
        data = mujoco.MjData(self.model)
        data.qpos[:] = self.data.qpos
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        lo, hi = self.model.jnt_range[:n, 0], self.model.jnt_range[:n, 1]
        limited = self.model.jnt_limited[:n].astype(bool) & (hi > lo)
        target = np.asarray(tip_xyz, dtype=np.float64)
        d = self.spec.tip_dims
        fwd = None if forward is None else np.asarray(forward, dtype=np.float64) / np.linalg.norm(forward)
        for _ in range(iterations):
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            err = target[:d] - data.xpos[self.tip_id][:d]
            mujoco.mj_jacBody(self.model, data, jacp, jacr, self.tip_id)
            J = jacp[:d, :n]
            if fwd is not None:
                axes = data.xmat[self.tip_id].reshape(3, 3)
                up = np.array([0.0, 0.0, 1.0 if axes[2, 2] >= 0 else -1.0])  # z up or down, whichever is nearer
                rot = np.cross(axes[:, 0], fwd) + np.cross(axes[:, 2], up)
                err = np.concatenate([err, 0.3 * rot])
                J = np.vstack([J, 0.3 * jacr[:, :n]])
            if np.linalg.norm(err) < 1e-4:
                break
            dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(len(err)), err)
            data.qpos[:n] += np.clip(dq, -0.2, 0.2)
            data.qpos[:n] = np.where(limited, np.clip(data.qpos[:n], lo, hi), data.qpos[:n])
        return data.qpos[:n].copy()
