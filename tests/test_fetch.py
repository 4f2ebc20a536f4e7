"""fetch-pick-place and fetch-push: Gymnasium-Robotics' FetchPickAndPlace and FetchPush wrapped to the
project's task contract."""

import itertools
import json

import numpy as np
import pytest

from visuomotor.cli import main
from visuomotor.data.episodes import EpisodeDataset
from visuomotor.envs import make_task_env
from visuomotor.envs.fetch import FETCH, FETCH_GRAPH, FETCH_PUSH, FETCH_PUSH_GRAPH


@pytest.fixture(scope="module", params=["fetch-pick-place", "fetch-push"])
def env(request):
    e = make_task_env(request.param)
    yield e
    e.close()


def test_the_env_keeps_the_contract_and_is_reproducible(env):
    obs, info = env.reset(seed=3, options={"condition": "trained", "position": (0.05, -0.10)})
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["joints"].shape == (5,) and obs["joints"].dtype == np.float32
    assert {"block_pose", "attractor", "in_goal", "is_success", "position", "clamped"} <= set(info)
    # The block where asked (table frame), resting on the table; the gripper at HOME with open fingers.
    np.testing.assert_allclose(info["block_pose"][:2], (0.05, -0.10), atol=1e-6)
    assert info["attractor"] == "HOME" and not info["in_goal"] and not info["is_success"]
    # Every start at least 10 cm from the gripper's (Gymnasium-Robotics' rule); one in the fingers is refused.
    task = env.unwrapped.task
    assert min(np.hypot(*p) for p in task.grid_positions() + task.heldout_positions()) >= 0.1
    with pytest.raises(ValueError, match="in or against the fingers"):
        env.reset(seed=0, options={"position": (0.0, 0.02)})
    frames = []
    for _ in range(2):
        env.reset(seed=3, options={"condition": "distractor"})
        steps = [env.step(np.array([0.5, -0.2, 0.1, 1.0], np.float32)) for _ in range(5)]
        frames.append(np.stack([s[0]["image"] for s in steps]))
    np.testing.assert_array_equal(frames[0], frames[1])  # same seed, same options: the same frames
    _, _, _, _, info = env.step(np.array([3.0, 0.0, 0.0, 0.0]))
    assert info["clamped"]  # Fetch's action is in [-1, 1]: anything beyond is clamped and reported
    with pytest.raises(ValueError, match="finite action"):
        env.step(np.array([np.nan, 0.0, 0.0, 0.0]))
    # get_state / set_state round trip: the same observation after restoring
    env.reset(seed=0)
    state = env.unwrapped.get_state()
    first = env.step(np.array([0.3, 0.3, 0.0, -1.0]))[0]["joints"]
    env.unwrapped.set_state(state)
    np.testing.assert_array_equal(env.step(np.array([0.3, 0.3, 0.0, -1.0]))[0]["joints"], first)
    with pytest.raises(ValueError, match="a state of"):
        env.unwrapped.set_state(state[:-6])


def test_the_camera_sees_the_block_at_every_start_and_at_the_goal(env):
    """The block's pixels at 64x64 (the frame with the block against the frame without it): at every
    start of both position sets and at the goal, none hidden by the gripper at HOME."""
    import mujoco

    base = env.unwrapped
    task = base.task
    for x, y in [*task.grid_positions(), *task.heldout_positions(), task.goal]:
        env.reset(seed=0, options={"position": (0.05, -0.20)})
        base.place_block(x, y)
        with_block = base.fetch.render().astype(int)
        base.fetch.data.qpos[base._block_qpos + 2] = -1.0  # under the floor
        mujoco.mj_forward(base.fetch.model, base.fetch.data)
        changed = (np.abs(with_block - base.fetch.render().astype(int)).sum(axis=-1) > 30).sum()
        assert changed >= 40, ((x, y), changed)  # 63-88 here; the earlier side camera: 1 at the goal, under HOME


def test_the_distractor_condition_adds_one_object_beside_the_path(env):
    """The distractor condition (docs/fetch.md): one extra object of a random shape and colour (the block's colour on
    another shape included) beside the block's path, and the table in another colour; none otherwise."""
    from visuomotor.envs.fetch import DISTRACTOR_SHAPES, DISTRACTOR_X, DISTRACTOR_Y, PARKED

    base = env.unwrapped
    model = base.fetch.model
    bodies = {name: body for name, (body, _) in base._distractors.items()}

    def shown() -> dict[str, np.ndarray]:
        at = {n: model.body_pos[b] - [*base.origin[:2], 0] for n, b in bodies.items()}
        return {n: p for n, p in at.items() if p[2] > PARKED[2]}

    shapes, block_coloured = set(), 0
    for seed in range(12):
        env.reset(seed=seed, options={"condition": "distractor"})
        ((name, pos),) = shown().items()
        assert name == base.distractor and DISTRACTOR_X[0] <= abs(pos[0]) <= DISTRACTOR_X[1]
        assert DISTRACTOR_Y[0] <= pos[1] <= DISTRACTOR_Y[1] and pos[2] == pytest.approx(base.block_z)
        shapes.add(name)
        block_coloured += bool(np.array_equal(model.geom_rgba[base._distractors[name][1]], base._block_rgba))
    assert shapes == set(DISTRACTOR_SHAPES) and block_coloured >= 1
    env.reset(seed=0, options={"condition": "trained"})
    assert shown() == {} and base.distractor is None  # parked again: the other conditions have none


def _unit_names(out, graph, demos):
    """The unit names of every demo of ``out``, after checking that its units tile it and follow ``graph``."""
    with EpisodeDataset(out) as ds:
        assert len(ds) == demos and ds.task_graph == graph
        names = []
        for demo in ds:
            units = demo.units
            assert units is not None and units[0].t_start == 0 and units[-1].t_end == demo.num_samples
            assert all(a.t_end == b.t_start and a.to_state == b.from_state for a, b in itertools.pairwise(units))
            names.append([u.name for u in units])
    return names


def _collected_units(task, out, graph, demos):
    """``collect --task TASK`` at the held-out positions, one demo each plus a disturbed one."""
    args = ["collect", "--task", task, "--out", str(out), "--positions", "heldout"]
    assert main([*args, "--demos-per-position", "1", "--recover-share", "0.2", "--quiet"]) == 0
    return _unit_names(out, graph, demos)


def test_the_quick_demo_runs_part_a_on_pick_and_place_with_the_regrasp_loop(tmp_path):
    """``demo --task fetch-pick-place --quick``: its demos (one per held-out position and a disturbed one)
    succeed, their units tile them and follow the task graph, the disturbed one has the regrasp loop; the
    encoder, the LSTM (predicting the next gripper position and finger command, which the command space
    turns into Fetch's displacement action) and every condition's episode run to their end."""
    out = tmp_path / "demo"
    assert main(["demo", "--task", "fetch-pick-place", "--quick", "--out", str(out)]) == 0
    names = _unit_names(out / "data.h5", FETCH_GRAPH, len(FETCH.heldout_positions()) + 1)
    assert names[0] == ["approach", "grasp", "transport", "place", "retreat"]
    assert names[-1] == ["approach", "grasp", "regrasp", "grasp", "transport", "place", "retreat"]
    results = json.loads((out / "results.json").read_text())
    assert set(results["conditions"]) == {"trained", "heldout", "distractor", "disturbed"}
    for condition in results["conditions"]:
        (episode,) = json.loads((out / f"run_{condition}.json").read_text())["per_episode"]
        assert episode["steps"] == FETCH.time_limit or episode["success"]  # ran to its end: no stop, no error
    assert json.loads((out / "config.json").read_text())["evaluate"]["task"] == "fetch-pick-place"
    assert (out / "report.md").is_file() and len(results["trajectory"]["episodes"]) == 1


def test_push_demos_follow_the_graph_and_the_disturbed_one_realigns(tmp_path):
    """``collect --task fetch-push``: every demo succeeds and its units tile it; a disturbed demo (the
    block knocked off the line during the push) goes round the realign loop; ``run --policy expert``
    succeeds on the disturbed condition through that loop."""
    names = _collected_units(
        "fetch-push", tmp_path / "push.h5", FETCH_PUSH_GRAPH, len(FETCH_PUSH.heldout_positions()) + 1
    )
    assert names[0] == ["approach", "push", "retreat"]
    assert names[-1] == ["approach", "push", "realign", "push", "retreat"]
    doc = tmp_path / "run.json"
    argv = ["run", "--policy", "expert", "--task", "fetch-push", "--condition", "disturbed", "--episodes", "2"]
    assert main([*argv, "--quiet", "--json", str(doc)]) == 0
    run = json.loads(doc.read_text())
    for e in run["per_episode"]:  # the expert's labels, and the simulator's account of the states it rested in
        units = e["units"]  # realign, push: once or more (a 32 cm push may need two)
        assert e["success"] and units == e["env_units"] and units[:3] == ["approach", "push", "realign"], e
        assert units[-2:] == ["push", "retreat"] and set(units[2:-1]) == {"realign", "push"}, e
    assert run["units_taken"]["realign"] == {"episodes": 2, "succeeded": 2}


def test_the_command_space_turns_a_predicted_state_into_fetchs_action():
    import numpy as np

    from visuomotor.envs.fetch import COMMAND_SPACE
    from visuomotor.robot import CommandSpace, UnsafeCommandError

    current = np.array([0.0, 0.0, 0.10, 0.08, 1.0])
    target = np.array([0.01, -0.2, 0.10, 0.05, -1.0])
    # 1 cm of x is 0.2 of Fetch's 5 cm unit; 20 cm of y is clipped to the full -1; z stays; the finger
    # command passes as predicted (the finger opening itself is observed, not commanded).
    np.testing.assert_allclose(COMMAND_SPACE.command(target, current), [0.2, -1.0, 0.0, -1.0])
    assert COMMAND_SPACE.command(target, current).dtype == np.float32  # as Fetch's action space
    # A controller that gives Fetch's commands (the scripted expert): the state each asks for, and back
    # to the same float32 command (the round trip's error is ~1e-17, far below a float32 step).
    commands = np.random.default_rng(0).uniform(-1, 1, (200, 4)).astype(np.float32)
    for u in commands:
        assert np.array_equal(COMMAND_SPACE.command(COMMAND_SPACE.target(u, current), current), u)
    bounds = COMMAND_SPACE.step_bounds(5, 1.0)
    assert bounds[:3].tolist() == [0.05] * 3 and np.isinf(bounds[3:]).all()
    joint = CommandSpace()  # joint targets: the target itself (the robot clamps it)
    assert np.array_equal(joint.command(target, current), target)
    with pytest.raises(UnsafeCommandError):
        COMMAND_SPACE.command(np.full(5, np.nan), current)
    with pytest.raises(ValueError, match="delta_dims"):
        CommandSpace("cartesian_delta")


def test_the_disturbed_pull_out_follows_any_grasp_that_lifts_the_block():
    """The disturbed condition pulls out a block held 3 cm off the fingers' centre too (a learned grasp
    is seldom centred; the expert's centred ones are pulled out at the same step as before)."""
    import mujoco

    env = make_task_env("fetch-pick-place")
    base = env.unwrapped
    try:
        env.reset(seed=0, options={"condition": "disturbed", "position": (0.0, -0.10)})
        m, d = base.fetch.model, base.fetch.data
        a = base._block_qpos
        grip = d.site_xpos[base._grip_site].copy()
        d.qpos[a : a + 3] = grip + np.array([0.03, 0.0, 0.0])  # in the closed fingers' reach, off centre
        mujoco.mj_forward(m, d)
        assert base.gripper()[2] > 0.04 and base.finger_width() < FETCH.open_width
        assert base.carrying() and not base.holding() and base._disturb_due()
    finally:
        env.close()


def test_pick_and_place_counts_its_grasps_made_lost_and_made_again(tmp_path):
    """``info["grasps"]``: the block pulled out of the lifting fingers (disturbed) and fingers that close
    beside a block moved away under them both count as lost grasps, and the expert's regrasp as a grasp
    made again; ``run --json`` sums them as the regrasp loop taken in closed loop."""
    from visuomotor.envs import make_expert

    env = make_task_env("fetch-pick-place")
    base = env.unwrapped
    try:
        expert = make_expert("fetch-pick-place", base)

        def episode(condition, move_block=False):
            obs, info = env.reset(seed=1, options={"condition": condition, "position": (0.0, -0.10)})
            expert.reset(1)
            moved = not move_block
            for _ in range(FETCH.time_limit):
                obs, _, done, _, info = env.step(expert.act(obs))
                low_and_open = base.gripper()[2] < 0.01 and base.finger_width() > FETCH.open_width
                if not moved and expert.current_unit == "grasp" and low_and_open:
                    bx, by = base.block_pose()[:2]
                    base.place_block(bx + 0.03, by)  # the fingers now close beside it
                    moved = True
                if done:
                    break
            return info

        info = episode("trained")
        assert info["is_success"] and info["grasps"] == {"grasped": 1, "lost": 0, "regrasped": 0}
        info = episode("disturbed")
        assert info["is_success"] and info["grasps"] == {"grasped": 2, "lost": 1, "regrasped": 1}
        info = episode("trained", move_block=True)
        assert info["grasps"]["lost"] >= 1 and info["grasps"]["regrasped"] >= 1, info["grasps"]
    finally:
        env.close()
    doc = tmp_path / "run.json"
    argv = ["run", "--policy", "expert", "--task", "fetch-pick-place", "--condition", "disturbed", "--episodes", "2"]
    assert main([*argv, "--quiet", "--json", str(doc)]) == 0
    run = json.loads(doc.read_text())
    assert run["regrasp"] == {"episodes_with_a_lost_grasp": 2, "regrasped": 2, "succeeded": 2}
    assert all(e["grasps"]["lost"] == 1 for e in run["per_episode"])
