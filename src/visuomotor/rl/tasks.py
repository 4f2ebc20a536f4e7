"""Gymnasium's ``Pusher-v5`` and ``Reacher-v5`` and Gymnasium-Robotics' FetchPush (``fetch-push``) as
trajectory-optimisation tasks (docs/methods.md B2).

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

from visuomotor.envs.fetch import FETCH_PUSH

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
    # From beyond the goal, looking back along the push (world frame): the block stays in front of the
    # gripper that pushes it (part A's camera, facing the robot, saw it hidden as a push ended; from
    # above, the arm hides the table).
    "fetch-push": {"distance": 0.5, "elevation": -60.0, "azimuth": -90.0, "lookat": (1.34, 0.78, 0.42)},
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
    #: Where the tip stands to push (:func:`~visuomotor.rl.rollout.push_tip_target`): its height and its
    #: distance behind the object's centre, along the push.
    push_height: float = -0.26
    push_standoff: float = 0.08
    #: The initial controller's tip first rises this high, goes over to its first point behind the object
    #: and comes down there (None: straight there; Fetch's gripper would sweep the block aside on the way).
    approach_height: float | None = None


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
    # Block start positions (table frame of the Fetch tasks, docs/fetch.md), 13.5-18 cm from the goal on
    # the table and at least 8 cm from the gripper's start (the env refuses a block within 5 cm of it,
    # and every rollout moves it up to 2 cm); 25 control steps/s, so the episode is 2.4 s. The push is
    # part A's (the closed fingers' centre at the block's height, in contact 3.5 cm behind its centre).
    "fetch-push": TaskSpec(
        "fetch-push",
        3,
        "",
        "",
        (0.0, 0.12),
        ((0.08, -0.04), (-0.08, -0.04), (0.10, 0.03), (-0.10, 0.03)),
        3,
        60,
        ((0.09, -0.005), (-0.09, -0.005)),
        push_height=FETCH_PUSH.push_height,
        push_standoff=FETCH_PUSH.contact,
        approach_height=0.08,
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
    def joint_path(self, path: np.ndarray, forward: np.ndarray | None = None) -> np.ndarray:
        """Joint targets ``[T, n]`` along a tip path ``[T, 3]`` (:meth:`joint_target` at each point, each
        solve started from the previous one: a smooth joint path); the env's state is left as it was."""
        n = self.spec.arm_joints
        saved = self.data.qpos[:n].copy()
        q = np.zeros((len(path), n))
        for t, p in enumerate(path):
            q[t] = self.joint_target(p, forward=forward)
            self.data.qpos[:n] = q[t]
        self.data.qpos[:n] = saved
        return q

    def pose_goal(self, condition: int) -> None:
        """Put the scene in the goal configuration (the image the vision cost's targets come from): Pusher's
        object on the goal and the tip where the push ends, the palm as it ends it; Reacher's tip on the
        nominal target."""
        from visuomotor.rl.rollout import push_tip_target

        n = self.spec.arm_joints
        self.reset(condition, np.zeros(2), seed=0)
        if self.spec.goal_xy is not None:
            goal = np.asarray(self.spec.goal_xy)
            off = goal - np.asarray(self.spec.conditions[condition])
            tip = push_tip_target(self, condition, off)
            q = self.joint_target(tip, forward=np.append(off, 0.0))
            self.reset(condition, off, seed=0)
        else:
            q = self.joint_target(np.append(np.asarray(self.spec.conditions[condition]), 0.0))
        qpos = self.data.qpos.copy()
        qpos[:n] = q
        self.base.set_state(qpos, np.zeros_like(self.data.qvel))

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


class FetchPushTask(GymTask):
    """Gymnasium-Robotics' FetchPush (``fetch-push``: the project's wrapper, :class:`~visuomotor.envs.fetch.
    FetchPushEnv`, its camera and table frame) as a trajectory-optimisation task with :class:`GymTask`'s
    interface. The gripper is position-controlled through Fetch's mocap, so its "joints" are the grip
    site's position (table frame, m) and the action is Fetch's Cartesian displacement (1 = 5 cm per step)
    of it, the fingers held closed; the object is the block. Each rollout steps the Gymnasium-Robotics env
    itself; a step renders only when the state or a video asks (a reset renders the wrapper's first frame)."""

    def __init__(self, env_id: str = "fetch-push", image_size: int = 64, render: bool = False) -> None:
        from visuomotor.envs.fetch import FetchPushEnv

        if env_id != "fetch-push":
            raise ValueError(f"FetchPushTask runs 'fetch-push', got {env_id!r}")
        self.spec = SPECS[env_id]
        cam = {k: (np.array(v) if isinstance(v, tuple) else v) for k, v in CAMERAS[env_id].items()}
        self.wrapper = FetchPushEnv(image_size=image_size, camera=cam)
        self.fetch: Any = self.wrapper.fetch
        self.model, self.data = self.fetch.model, self.fetch.data
        self.dt = float(self.fetch.dt)
        self.du = 3
        self.u_low, self.u_high = -np.ones(3), np.ones(3)
        self._prev = np.zeros(3)

    def tip(self) -> np.ndarray:
        return self.wrapper.gripper()

    def object_xy(self) -> np.ndarray:
        return self.wrapper.block_pose()[:2].copy()

    def reset(self, condition: int, offset: np.ndarray, seed: int) -> None:
        """Reset Fetch with the gripper at its start and the block at ``conditions[condition] + offset``."""
        xy = np.asarray(self.spec.conditions[condition]) + offset
        self.wrapper.reset(seed=seed, options={"condition": "trained", "position": (float(xy[0]), float(xy[1]))})
        self._prev = self.wrapper.gripper()

    def step(self, u: np.ndarray) -> np.ndarray:
        """Send a gripper displacement (clamped to [-1, 1], 1 = 5 cm), the fingers closed; returns it."""
        u = np.clip(np.asarray(u, dtype=np.float64), self.u_low, self.u_high)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"non-finite command {u}; the env was not stepped")
        self._prev = self.wrapper.gripper()
        self.fetch.step(np.append(u, -1.0).astype(np.float32))
        return u

    def render(self) -> np.ndarray:
        return np.ascontiguousarray(self.fetch.render())

    def proprio(self) -> np.ndarray:
        """The grip site's position and its velocity over the last step."""
        g = self.wrapper.gripper()
        return np.concatenate([g, (g - self._prev) / self.dt])

    def object_velocity(self) -> np.ndarray:
        return self.wrapper.block_velocity()[:2]

    def close(self) -> None:
        self.wrapper.close()

    def joint_path(self, path: np.ndarray, forward: np.ndarray | None = None) -> np.ndarray:
        """The gripper's targets are the path itself."""
        return np.asarray(path, dtype=np.float64).copy()

    def pose_goal(self, condition: int) -> None:
        """The block on the goal and the gripper where the push ends: the block is set aside, the gripper
        driven there (over the block's side, then down), the block put on the goal."""
        from visuomotor.rl.rollout import push_tip_target

        goal = np.asarray(self.spec.goal_xy)
        off = goal - np.asarray(self.spec.conditions[condition])
        end = push_tip_target(self, condition, off)
        self.reset(condition, np.zeros(2), seed=0)
        self.wrapper.place_block(0.25, -0.25)  # out of the gripper's way
        for target in (np.array([end[0], end[1], end[2] + 0.08]), end):
            for _ in range(40):
                self.step(np.clip((target - self.wrapper.gripper()) / 0.05, -0.5, 0.5))
        self.wrapper.place_block(float(goal[0]), float(goal[1]))


def make_task(env_id: str, image_size: int = 64, render: bool = False) -> GymTask:
    """The RL task of ``env_id``: a Gymnasium MuJoCo env (:class:`GymTask`) or Fetch (:class:`FetchPushTask`)."""
    if env_id == "fetch-push":
        return FetchPushTask(env_id, image_size=image_size, render=render)
    return GymTask(env_id, image_size=image_size, render=render)
