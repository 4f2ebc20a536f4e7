"""Gymnasium-Robotics' Fetch tasks (their MuJoCo models, dynamics and success test) as compound tasks.

The wrappers add what the project's contract asks of a task (docs/task.md): a fixed close camera with shadows
and reflections off, ``{"image", "joints"}`` observations (``joints``: the gripper's position in the table
frame, its finger opening in metres and the last finger command), the conditions, and ``info`` with
``block_pose``, ``attractor``, ``in_goal`` and ``is_success``. The action is Fetch's own: a Cartesian gripper
displacement (1 = 5 cm) and a finger command, each in [-1, 1]; :data:`COMMAND_SPACE` says so to a policy
that predicts the next ``joints``.

``fetch-pick-place`` (FetchPickAndPlace): HOME -approach-> ABOVE_BLOCK -grasp-> GRASPED -transport-> AT_GOAL
-place-> PLACED -retreat-> HOME, and ``regrasp`` GRASPED -> ABOVE_BLOCK when the lifted gripper holds no
block (a missed grasp, or the disturbed condition's block pulled out of the fingers as they lift it).

``fetch-push`` (FetchPush, the fingers held closed): HOME -approach-> BEHIND_BLOCK -push-> PUSHED -retreat->
HOME, and ``realign`` PUSHED -> BEHIND_BLOCK when the stroke ended without the block in the goal (it turned
off the line, or the disturbed condition knocked it aside during the push).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from visuomotor.envs.names import FETCH_TIME_LIMIT
from visuomotor.envs.task_graph import TaskGraph, Unit
from visuomotor.robot import CommandSpace

FETCH_GRAPH = TaskGraph(
    name="fetch-pick-place",
    states=("HOME", "ABOVE_BLOCK", "GRASPED", "AT_GOAL", "PLACED"),
    units=(
        Unit("approach", "HOME", "ABOVE_BLOCK", "open fingers over the block"),
        Unit("grasp", "ABOVE_BLOCK", "GRASPED", "down, close, lift"),
        Unit("transport", "GRASPED", "AT_GOAL", "the block between the fingers"),
        Unit("regrasp", "GRASPED", "ABOVE_BLOCK", "no block between the fingers: back over it"),
        Unit("place", "AT_GOAL", "PLACED", "down, open, up"),
        Unit("retreat", "PLACED", "HOME", "back to the start posture"),
    ),
    start_state="HOME",
    final_state="HOME",
)
FETCH_PUSH_GRAPH = TaskGraph(
    name="fetch-push",
    states=("HOME", "BEHIND_BLOCK", "PUSHED"),
    units=(
        Unit("approach", "HOME", "BEHIND_BLOCK", "over the block, down behind it on the line to the goal"),
        Unit("push", "BEHIND_BLOCK", "PUSHED", "along the line until the block is on the goal"),
        Unit("realign", "PUSHED", "BEHIND_BLOCK", "the block not in the goal: up, behind it again, down"),
        Unit("retreat", "PUSHED", "HOME", "up and back to the start posture"),
    ),
    start_state="HOME",
    final_state="HOME",
)


@dataclass(frozen=True)
class FetchGeometry:
    """The task's numbers (table frame: origin under the gripper's start, x away from the robot's base, y to
    its left, metres); they define success for every Fetch figure."""

    #: Block start grid (x, y): 3 x 3 positions 5 cm apart, every one at least 10 cm from the gripper's
    #: start (Gymnasium-Robotics' own rule for its random starts); held out: the 4 cell centres.
    grid_x: tuple[float, ...] = (-0.05, 0.0, 0.05)
    grid_y: tuple[float, ...] = (-0.20, -0.15, -0.10)
    #: The goal on the table (Gymnasium-Robotics' success test: the block within 5 cm of it).
    goal: tuple[float, float] = (0.0, 0.12)
    distance_threshold: float = 0.05
    #: Carry height of the gripper above the block's resting centre, and "at" tolerances.
    lift: float = 0.10
    tolerance: float = 0.015
    #: Finger opening (sum of both finger joints, m) above which the gripper counts as open.
    open_width: float = 0.06
    #: 25 control steps/s (20 substeps of 2 ms); the time limit in steps (the registered envs').
    time_limit: int = FETCH_TIME_LIMIT
    #: Disturbed: the block is moved once this far (m): out of the lifting fingers (pick-and-place), off
    #: the line of the push (push).
    drop: tuple[float, float] = (0.03, 0.06)
    #: Push: the grip site's height during a push (the block's centre), how far behind the block's centre
    #: it stands before a push and where it stops behind the goal (the block's half width and a finger).
    push_height: float = 0.0
    standoff: float = 0.06
    contact: float = 0.035

    def grid_positions(self) -> list[tuple[float, float]]:
        return [(x, y) for y in self.grid_y for x in self.grid_x]

    def heldout_positions(self) -> list[tuple[float, float]]:
        xs = [(a + b) / 2 for a, b in zip(self.grid_x, self.grid_x[1:], strict=False)]
        ys = [(a + b) / 2 for a, b in zip(self.grid_y, self.grid_y[1:], strict=False)]
        return [(x, y) for y in ys for x in xs]

    @property
    def control_hz(self) -> float:
        return 25.0


FETCH = FetchGeometry()
#: Push: the block starts 22-32 cm in front of the goal (the same grid); disturbed: knocked 6-9 cm aside,
#: clear of the fingers.
FETCH_PUSH = FetchGeometry(drop=(0.06, 0.09))
#: A block start nearer the gripper's start than this (m) would lie in or against the fingers.
MIN_START_DISTANCE = 0.05
#: Half the block's edge (Gymnasium-Robotics' 5 cm cube), and how far above its resting centre (m) it
#: counts as lifted.
BLOCK_HALF = 0.025
LIFTED = 0.01
#: Fetch's action from a predicted next ``joints``: the grip site's displacement (5 cm per unit), then the
#: finger command as predicted (``joints[4]``).
COMMAND_SPACE = CommandSpace("cartesian_delta", delta_dims=(0, 1, 2), scale=0.05, absolute_dims=(4,))
#: The camera: facing the robot across the table, looking down at 50 degrees, so that the block's starts,
#: HOME and the goal lie apart along the image's width (seen from the side, the goal lay under HOME).
CAMERA = {"distance": 0.6, "azimuth": 180.0, "elevation": -50.0, "lookat": np.array([1.34, 0.70, 0.44])}


#: The distractor condition's extra object (docs/task.md): one of these block-sized shapes (MuJoCo geom type,
#: half-sizes), on the table beside the block's path: |x| and y in these ranges (m, table frame).
DISTRACTOR_SHAPES: dict[str, tuple[int, tuple[float, float, float]]] = {
    "box": (int(mujoco.mjtGeom.mjGEOM_BOX), (0.025, 0.025, 0.025)),
    "cylinder": (int(mujoco.mjtGeom.mjGEOM_CYLINDER), (0.025, 0.025, 0.0)),
    "sphere": (int(mujoco.mjtGeom.mjGEOM_SPHERE), (0.025, 0.0, 0.0)),
}
DISTRACTOR_X = (0.12, 0.16)
DISTRACTOR_Y = (-0.20, 0.10)
#: Where a distractor object waits when it is not shown (under the floor: it touches nothing).
PARKED = (0.0, 0.0, -1.0)


def with_distractors(base: Any) -> Any:
    """``base`` (a Gymnasium-Robotics Fetch env class) whose model also holds the distractor objects: one
    static body per shape of :data:`DISTRACTOR_SHAPES`, parked, added through ``MjSpec`` to the env's own
    model file. Their initialisation is theirs, but for the model's source."""

    class WithDistractors(base):
        def _initialize_simulation(self) -> None:
            given: Any = getattr(self, "initial_qpos")  # noqa: B009 (their __init__ sets it, untyped)
            spec = mujoco.MjSpec.from_file(self.fullpath)
            for name, (kind, size) in DISTRACTOR_SHAPES.items():
                body = spec.worldbody.add_body(name=f"distractor_{name}", pos=list(PARKED))
                body.add_geom(name=f"distractor_{name}", type=mujoco.mjtGeom(kind), size=list(size), rgba=[1, 1, 1, 1])
            self.model = spec.compile()
            self.data = self._mujoco.MjData(self.model)
            self._model_names = self._utils.MujocoModelNames(self.model)
            self.model.vis.global_.offwidth = self.width
            self.model.vis.global_.offheight = self.height
            self._env_setup(initial_qpos=given)
            self.initial_time = self.data.time
            self.initial_qpos = np.copy(self.data.qpos)
            self.initial_qvel = np.copy(self.data.qvel)

    WithDistractors.__name__ = WithDistractors.__qualname__ = base.__name__
    return WithDistractors


def _joint_dims(model: Any, joint_id: int, free: int, ball: int) -> int:
    kind = int(model.jnt_type[joint_id])
    return free if kind == int(mujoco.mjtJoint.mjJNT_FREE) else ball if kind == int(mujoco.mjtJoint.mjJNT_BALL) else 1


def _joint(model: Any, name: str) -> int:
    joint_id = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name))
    if joint_id < 0:
        raise KeyError(f"no joint {name!r} in the model")
    return joint_id


def _import_robotics() -> Any:
    """``gymnasium_robotics``, imported without its notice about the Adroit tasks on stderr (not used here)."""
    import contextlib
    import io

    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics
    return gymnasium_robotics


def patch_joint_helpers() -> None:
    """Make Gymnasium-Robotics 1.4.2's joint helpers work with MuJoCo 4: they test ``model.jnt_type[i] in
    (mjJNT_HINGE, mjJNT_SLIDE)``, which a numpy integer no longer satisfies there, so every Fetch env fails
    at creation. The replacements compare plain integers and index the same slices."""
    _import_robotics()
    from gymnasium_robotics.utils import mujoco_utils

    def qpos(model: Any, name: str) -> slice:
        j = _joint(model, name)
        return slice(model.jnt_qposadr[j], model.jnt_qposadr[j] + _joint_dims(model, j, 7, 4))

    def qvel(model: Any, name: str) -> slice:
        j = _joint(model, name)
        return slice(model.jnt_dofadr[j], model.jnt_dofadr[j] + _joint_dims(model, j, 6, 3))

    def set_joint_qpos(model: Any, data: Any, name: str, value: Any) -> None:
        data.qpos[qpos(model, name)] = value

    def get_joint_qpos(model: Any, data: Any, name: str) -> np.ndarray:
        return np.array(data.qpos[qpos(model, name)])

    def set_joint_qvel(model: Any, data: Any, name: str, value: Any) -> None:
        data.qvel[qvel(model, name)] = value

    def get_joint_qvel(model: Any, data: Any, name: str) -> np.ndarray:
        return np.array(data.qvel[qvel(model, name)])

    for f in (set_joint_qpos, get_joint_qpos, set_joint_qvel, get_joint_qvel):
        setattr(mujoco_utils, f.__name__, f)


class FetchTaskEnv(gym.Env):
    """A Fetch task with the project's observations, conditions and info (module docstring); a task adds
    its graph's states (:meth:`attractor`) and its disturbance."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 25}  # noqa: RUF012 (gymnasium's)

    def __init__(self, fetch: Any, geometry: FetchGeometry, graph: TaskGraph, image_size: int) -> None:
        self.task = geometry
        self.command_space = COMMAND_SPACE
        self.task_graph = graph
        self.image_size = image_size
        self.fetch = fetch
        model = self.fetch.model
        model.light_castshadow[:] = 0
        model.mat_reflectance[:] = 0
        self._mat_rgba = model.mat_rgba.copy()
        # Looked up once: every step reads the grip site, the fingers and the block.
        self._grip_site = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "robot0:grip"))
        fingers = ("robot0:l_gripper_finger_joint", "robot0:r_gripper_finger_joint")
        self._finger_adr = [int(model.jnt_qposadr[_joint(model, n)]) for n in fingers]
        self._block_qpos = int(model.jnt_qposadr[_joint(model, "object0:joint")])
        self._block_qvel = int(model.jnt_dofadr[_joint(model, "object0:joint")])
        self._distractors = {
            name: (
                int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"distractor_{name}")),
                int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"distractor_{name}")),
            )
            for name in DISTRACTOR_SHAPES
        }
        block_mat = int(model.geom_matid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "object0")])
        self._block_rgba = model.mat_rgba[block_mat].copy()
        self.distractor: str | None = None
        self.origin = np.array(self.fetch.initial_gripper_xpos[:3], dtype=np.float64)
        self.block_z = float(self.fetch.height_offset)
        self.home = np.array([0.0, 0.0, self.origin[2] - self.block_z])
        self.action_space = self.fetch.action_space
        self.observation_space = gym.spaces.Dict(
            {
                "image": gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
                "joints": gym.spaces.Box(-np.inf, np.inf, (5,), np.float32),
            }
        )
        self._drop_done = True
        self._clamped = False
        self._fingers = -1.0
        self._prev_grip = np.zeros(3)
        self.condition = "trained"
        self.position = (0.0, 0.0)

    # ------------------------------------------------------------------ the robot's view
    #: Where the grip site may be sent (table frame, m), the finger opening (m) and command: the
    #: limits of the robot protocol (:class:`~visuomotor.robot.Robot`) that the runner clamps to.
    LIMITS = (np.array([-0.25, -0.3, -0.03, 0.0, -1.0]), np.array([0.25, 0.25, 0.3, 0.11, 1.0]))

    @property
    def control_period(self) -> float:
        return 1.0 / self.task.control_hz

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.LIMITS[0].copy(), self.LIMITS[1].copy()

    @property
    def max_joint_step(self) -> float:
        """Fetch moves its gripper at most 5 cm a step (a full displacement command)."""
        return self.command_space.scale

    def gripper(self) -> np.ndarray:
        """The grip site in the table frame (z above the resting block's centre), metres."""
        p = np.array(self.fetch.data.site_xpos[self._grip_site])
        return np.array([p[0] - self.origin[0], p[1] - self.origin[1], p[2] - self.block_z])

    def finger_width(self) -> float:
        return float(sum(self.fetch.data.qpos[a] for a in self._finger_adr))

    def block_pose(self) -> np.ndarray:
        """The block's centre in the table frame and its quaternion ``[7]``."""
        a = self._block_qpos
        q = np.array(self.fetch.data.qpos[a : a + 7])
        q[:3] -= [self.origin[0], self.origin[1], self.block_z]
        return q

    def block_velocity(self) -> np.ndarray:
        """The block's linear velocity ``[3]`` (m/s; the table frame's axes are the world's)."""
        a = self._block_qvel
        return np.array(self.fetch.data.qvel[a : a + 3], dtype=np.float64)

    def goal(self) -> np.ndarray:
        return np.array([self.task.goal[0], self.task.goal[1], 0.0])

    def at_home(self) -> bool:
        return bool(np.linalg.norm(self.gripper() - self.home) < 2 * self.task.tolerance)

    def attractor(self) -> str | None:
        """The state of the task graph the gripper rests in (its pose and fingers), or ``None`` between
        them (a gripper passing through a state's pose, e.g. HOME on the way to the goal, is not in it)."""
        if np.linalg.norm(self.gripper() - self._prev_grip) > 0.002:
            return None
        return self._state()

    def _state(self) -> str | None:
        """The state whose pose and fingers the gripper has, or ``None``."""
        raise NotImplementedError

    def _disturb_due(self) -> bool:
        """The disturbed condition's moment to move the block (once per episode)."""
        raise NotImplementedError

    def _disturb(self) -> None:
        raise NotImplementedError

    def in_goal(self) -> bool:
        return bool(np.linalg.norm(self.block_pose()[:3] - self.goal()) < self.task.distance_threshold)

    def _obs(self) -> dict[str, np.ndarray]:
        joints = np.append(self.gripper(), [self.finger_width(), self._fingers]).astype(np.float32)
        return {"image": np.ascontiguousarray(self.fetch.render()), "joints": joints}

    def _info(self) -> dict[str, Any]:
        in_goal = self.in_goal()
        success = bool(in_goal and self.at_home())
        return {
            "block_pose": self.block_pose(),
            # Success ends the episode as the gripper arrives home: it is there, if not yet at rest.
            "attractor": self.task_graph.final_state if success else self.attractor(),
            "in_goal": in_goal,
            "is_success": success,
            "position": self.position,
            "clamped": self._clamped,
        }

    # ------------------------------------------------------------------ gymnasium
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        options = dict(options or {})
        self.condition = options.get("condition", "trained")
        rng = np.random.default_rng([0 if seed is None else int(seed), 31337])
        position = options.get("position")
        if position is None:
            pool = self.task.heldout_positions() if self.condition == "heldout" else self.task.grid_positions()
            position = pool[int(rng.integers(len(pool)))]
        self.position = (float(position[0]), float(position[1]))
        if np.hypot(*self.position) < MIN_START_DISTANCE:
            raise ValueError(
                f"{type(self).__name__}.reset: the block's start {self.position} is within {MIN_START_DISTANCE} m "
                "of the gripper's start (0, 0): it would lie in or against the fingers"
            )
        self.fetch.reset(seed=seed)
        m, d = self.fetch.model, self.fetch.data
        a = self._block_qpos
        d.qpos[a : a + 3] = [self.origin[0] + self.position[0], self.origin[1] + self.position[1], self.block_z]
        d.qpos[a + 3 : a + 7] = [1.0, 0.0, 0.0, 0.0]
        self.fetch.goal = np.array(
            [self.origin[0] + self.task.goal[0], self.origin[1] + self.task.goal[1], self.block_z]
        )
        self.fetch._render_callback()  # the goal marker where the goal now is
        m.mat_rgba[:] = self._mat_rgba
        for body, _ in self._distractors.values():
            m.body_pos[body] = PARKED
        self.distractor = None
        if self.condition == "distractor":  # the table and the floor in other colours, and an extra object
            for name in ("table_mat", "floor_mat"):
                m.mat_rgba[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, name), :3] = rng.uniform(0.3, 1.0, 3)
            self._show_distractor(rng)
        self._drop_done = self.condition != "disturbed"
        self._drop_rng = rng
        mujoco.mj_forward(m, d)
        self._prev_grip = self.gripper()
        self._clamped = False
        self._fingers = -1.0  # the fingers start closed
        self._start_tracking()
        return self._obs(), self._info()

    def _start_tracking(self) -> None:
        """Reset what a task counts over an episode (pick-and-place: its grasps)."""

    def _track(self) -> None:
        """Count a task's events after a step (pick-and-place: grasps made and lost)."""

    def _show_distractor(self, rng: np.random.Generator) -> None:
        """Put one shape on the table beside the block's path (every shape stands 5 cm tall, as the block),
        in a random colour; a cylinder or a sphere a third of the time in the block's own."""
        m = self.fetch.model
        self.distractor = list(DISTRACTOR_SHAPES)[int(rng.integers(len(DISTRACTOR_SHAPES)))]
        body, geom = self._distractors[self.distractor]
        x = rng.choice([-1.0, 1.0]) * rng.uniform(*DISTRACTOR_X)
        m.body_pos[body] = [self.origin[0] + x, self.origin[1] + rng.uniform(*DISTRACTOR_Y), self.block_z]
        same = self.distractor != "box" and rng.uniform() < 1 / 3
        m.geom_rgba[geom] = self._block_rgba if same else [*rng.uniform(0.0, 1.0, 3), 1.0]

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,) or not np.all(np.isfinite(action)):
            raise ValueError(f"FetchPickPlaceEnv.step: a finite action of shape (4,), got {action}")
        clipped = np.clip(action, -1.0, 1.0)
        self._clamped = bool(np.any(clipped != action))
        self._prev_grip = self.gripper()
        self.fetch.step(clipped)
        self._fingers = float(clipped[3])
        if not self._drop_done and self._disturb_due():
            self._drop_done = True
            self._disturb()
        self._track()
        info = self._info()
        return self._obs(), float(info["is_success"]), bool(info["is_success"]), False, info

    def place_block(self, x: float, y: float) -> None:
        """Put the block at rest at ``(x, y)`` on the table (table frame)."""
        m, d = self.fetch.model, self.fetch.data
        a = self._block_qpos
        d.qpos[a : a + 7] = [self.origin[0] + x, self.origin[1] + y, self.block_z, 1.0, 0.0, 0.0, 0.0]
        d.qvel[self._block_qvel : self._block_qvel + 6] = 0.0
        mujoco.mj_forward(m, d)

    def get_state(self) -> np.ndarray:
        """The simulator's state (MuJoCo's integration state): with the seed and options, enough to re-render."""
        m, d = self.fetch.model, self.fetch.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, state, spec)
        return state

    def set_state(self, state: np.ndarray) -> None:
        m, d = self.fetch.model, self.fetch.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state, size = np.asarray(state, dtype=np.float64), mujoco.mj_stateSize(m, spec)
        if state.shape != (size,):
            raise ValueError(
                f"{type(self).__name__}.set_state: a state of {size} values, got shape "
                f"{state.shape} (a state recorded by another model of the task, e.g. before its distractor objects)"
            )
        mujoco.mj_setState(m, d, state, spec)
        mujoco.mj_forward(m, d)
        self._prev_grip = self.gripper()  # a restored state is one the gripper rests in

    def close(self) -> None:
        self.fetch.close()


class FetchPickPlaceEnv(FetchTaskEnv):
    """FetchPickAndPlace (``fetch-pick-place``), its goal on the table."""

    def __init__(self, image_size: int = 64, geometry: FetchGeometry = FETCH) -> None:
        patch_joint_helpers()
        from gymnasium_robotics.envs.fetch.pick_and_place import MujocoFetchPickAndPlaceEnv

        fetch = with_distractors(MujocoFetchPickAndPlaceEnv)(
            render_mode="rgb_array", width=image_size, height=image_size, default_camera_config=CAMERA
        )
        fetch.target_in_the_air = False  # the goal on the table: placing is a unit of its own
        super().__init__(fetch, geometry, FETCH_GRAPH, image_size)

    def holding(self) -> bool:
        """The block between the closed fingers."""
        near = np.linalg.norm(self.block_pose()[:3] - self.gripper()) < 0.02
        return bool(near and self.finger_width() < self.task.open_width)

    def _start_tracking(self) -> None:
        self._carried = self._attempt = False
        self.grasps = {"grasped": 0, "lost": 0, "regrasped": 0}

    def _track(self) -> None:
        """Count the grasps (the closed fingers lift the block, held anywhere between them: a learned grasp
        is seldom centred as :meth:`holding` asks), the grasps lost (it leaves them away from the goal:
        slipped, or pulled out in the disturbed condition; or fingers closed low at the block rise without
        it) and the regrasps (a grasp after a loss): the regrasp loop in closed loop."""
        g, block, counts = self.gripper(), self.block_pose()[:3], self.grasps
        closed, reach = self.finger_width() < self.task.open_width, BLOCK_HALF + self.task.tolerance
        carried = self._carries(g, block, closed)
        low = g[2] < self.task.lift / 2
        at_goal = np.linalg.norm(block[:2] - self.goal()[:2]) < self.task.distance_threshold
        at_block = np.linalg.norm(g[:2] - block[:2]) < reach
        if carried and not self._carried:
            counts["grasped"] += 1
            counts["regrasped"] += int(counts["lost"] > 0)
            self._attempt = False
        elif self._carried and not carried and not at_goal:
            counts["lost"] += 1
        if not carried and closed and low and at_block and not at_goal:
            self._attempt = True  # the fingers closed at the block: a grasp unless they rise without it
        elif self._attempt and not carried and not low:
            counts["lost"] += 1
            self._attempt = False
        self._carried = carried

    def _info(self) -> dict[str, Any]:
        return {**super()._info(), "grasps": dict(self.grasps)}

    def _state(self) -> str | None:
        g, tol, lift = self.gripper(), self.task.tolerance, self.task.lift
        opened = self.finger_width() >= self.task.open_width
        block, goal = self.block_pose()[:3], self.goal()
        if np.linalg.norm(g - self.home) < 2 * tol:  # the fingers start closed: any opening
            return "HOME"
        if abs(g[2] - lift) < tol:
            over_goal = np.linalg.norm(g[:2] - goal[:2]) < tol
            if over_goal:
                return "PLACED" if opened else "AT_GOAL"
            if opened and np.linalg.norm(g[:2] - block[:2]) < tol:
                return "ABOVE_BLOCK"
            if not opened:
                return "GRASPED"
        return None

    def carrying(self) -> bool:
        """The closed fingers lift the block, held anywhere between them (a learned grasp is seldom
        centred as :meth:`holding` asks)."""
        return self._carries(self.gripper(), self.block_pose()[:3], self.finger_width() < self.task.open_width)

    def _carries(self, grip: np.ndarray, block: np.ndarray, closed: bool) -> bool:
        """:meth:`carrying` from state already read (the grasp count reads it once per step)."""
        return bool(closed and block[2] > LIFTED and np.linalg.norm(block - grip) < BLOCK_HALF + self.task.tolerance)

    def _disturb_due(self) -> bool:  # any grasp that lifts the block, centred or not
        return self.carrying() and self.gripper()[2] > 0.04

    def _disturb(self) -> None:
        """Pull the lifted block out of the fingers and put it on the table beside them."""
        g = self.gripper()
        angle = self._drop_rng.uniform(0, 2 * np.pi)
        r = self._drop_rng.uniform(*self.task.drop)
        self.place_block(np.clip(g[0] + r * np.cos(angle), -0.12, 0.12), np.clip(g[1] + r * np.sin(angle), -0.25, 0.0))


class FetchPushEnv(FetchTaskEnv):
    """FetchPush (``fetch-push``): the fingers held closed (their command is ignored), the goal on the table."""

    def __init__(
        self, image_size: int = 64, geometry: FetchGeometry = FETCH_PUSH, camera: dict[str, Any] | None = None
    ) -> None:
        patch_joint_helpers()
        from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv

        fetch = with_distractors(MujocoFetchPushEnv)(
            render_mode="rgb_array", width=image_size, height=image_size, default_camera_config=camera or CAMERA
        )
        super().__init__(fetch, geometry, FETCH_PUSH_GRAPH, image_size)
        self._start_xy = np.zeros(2)

    def push_direction(self) -> np.ndarray:
        """The unit vector from the block to the goal on the table."""
        d = self.goal()[:2] - self.block_pose()[:2]
        return d / max(float(np.linalg.norm(d)), 1e-9)

    def behind_block(self) -> np.ndarray:
        """Where the grip site stands to push the block towards the goal."""
        xy = self.block_pose()[:2] - self.task.standoff * self.push_direction()
        return np.array([xy[0], xy[1], self.task.push_height])

    def _state(self) -> str | None:
        g, tol = self.gripper(), self.task.tolerance
        if np.linalg.norm(g - self.home) < 2 * tol:
            return "HOME"
        if abs(g[2] - self.task.push_height) < tol:
            if np.linalg.norm(g - self.behind_block()) < tol:
                return "BEHIND_BLOCK"
            if np.linalg.norm(g[:2] - self.goal()[:2]) < self.task.contact + 2 * tol:
                return "PUSHED"
        return None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        out = super().reset(seed=seed, options=options)
        self._start_xy = self.block_pose()[:2]
        return out

    def _disturb_due(self) -> bool:  # a push under way: the fingers low, the block 3 cm along
        low = abs(self.gripper()[2] - self.task.push_height) < self.task.tolerance
        return bool(low and np.linalg.norm(self.block_pose()[:2] - self._start_xy) > 0.03)

    def _disturb(self) -> None:
        """Knock the moving block sideways, off the line of the push."""
        b, d = self.block_pose()[:2], self.push_direction()
        side = np.array([-d[1], d[0]]) * (1.0 if self._drop_rng.uniform() < 0.5 else -1.0)
        xy = b + self._drop_rng.uniform(*self.task.drop) * side
        self.place_block(float(np.clip(xy[0], -0.15, 0.15)), float(np.clip(xy[1], -0.25, 0.1)))


#: The Fetch tasks by their command-line names.
FETCH_ENVS: dict[str, Callable[..., FetchTaskEnv]] = {"fetch-pick-place": FetchPickPlaceEnv, "fetch-push": FetchPushEnv}
