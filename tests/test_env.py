import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from visuomotor.envs import DEFAULT_TASK, ENV_ID, CompoundPushEnv, condition_positions, make_task_env
from visuomotor.envs.expert import ScriptedExpert
from visuomotor.robot import Robot, UnsafeCommandError, clamp_command


def test_gymnasium_env_checker_passes():
    e = gym.make(ENV_ID)
    try:
        check_env(e.unwrapped, skip_render_check=False)
    finally:
        e.close()


def test_registered_with_time_limit():
    e = gym.make(ENV_ID)
    try:
        assert e.spec.max_episode_steps == 400
        obs, info = e.reset(seed=0)
        assert set(obs) == {"image", "joints"}
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
        assert obs["joints"].shape == (5,) and obs["joints"].dtype == np.float32
        for key in ("block_pose", "attractor", "in_goal", "is_success", "clamped"):
            assert key in info
        assert info["attractor"] == "HOME"
    finally:
        e.close()


def test_image_size_128():
    e = make_task_env(image_size=128)
    try:
        obs, _ = e.reset(seed=0)
        assert obs["image"].shape == (128, 128, 3)
    finally:
        e.close()


def _expert_trace(env: CompoundPushEnv, seed: int, steps: int, condition: str = "disturbed"):
    obs, _ = env.reset(seed=seed, options={"condition": condition, "position": (0.02, 0.0)})
    expert = ScriptedExpert(env, seed=seed)
    frames, states = [obs["image"]], [env.get_state()]
    for _ in range(steps):
        obs, *_ = env.step(expert.act(obs))
        frames.append(obs["image"])
        states.append(env.get_state())
    return np.stack(frames), np.stack(states)


def test_same_seed_and_options_give_identical_frames_and_states(env):
    f1, s1 = _expert_trace(env, 3, 60)
    f2, s2 = _expert_trace(env, 3, 60)
    assert np.array_equal(f1, f2)
    assert np.array_equal(s1, s2)
    f3, _ = _expert_trace(env, 4, 60)
    assert not np.array_equal(f1, f3)  # the expert's noise comes from the seed


def test_state_restores_the_rendered_frame(env):
    frames, states = _expert_trace(env, 1, 40, condition="distractor")
    env.reset(seed=1, options={"condition": "distractor", "position": (0.02, 0.0)})
    env.set_state(states[25])
    assert np.array_equal(env.observe()["image"], frames[25])


def test_actions_are_clamped_to_limits_and_max_step(env):
    env.reset(seed=0)
    q0 = env.joints()
    far = env.upper + 1.0
    _, _, _, _, info = env.step(far.astype(np.float32))
    assert info["clamped"] is True
    moved = env.data.ctrl - q0
    assert np.all(np.abs(moved) <= env.max_joint_step + 1e-9)
    for _ in range(40):
        _, _, _, _, info = env.step(far.astype(np.float32))
    assert np.all(env.data.ctrl <= env.upper + 1e-9)
    assert np.all(env.joints() <= env.upper + 0.02)
    _, _, _, _, info = env.step(env.data.ctrl.astype(np.float32))
    assert info["clamped"] is False


def test_clamp_command_unit():
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    safe, clamped = clamp_command(np.array([0.5, -3.0]), np.array([0.0, -0.95]), lo, hi, 0.1)
    assert np.allclose(safe, [0.1, -1.0]) and clamped
    safe, clamped = clamp_command(np.array([0.05, 0.0]), np.zeros(2), lo, hi, 0.1)
    assert np.allclose(safe, [0.05, 0.0]) and not clamped
    with pytest.raises(UnsafeCommandError, match="NaN"):
        clamp_command(np.array([np.nan, 0.0]), np.zeros(2), lo, hi, 0.1)
    with pytest.raises(UnsafeCommandError, match="shape"):
        clamp_command(np.zeros(3), np.zeros(2), lo, hi, 0.1)


def test_nan_action_is_refused_and_the_arm_does_not_move(env):
    env.reset(seed=0)
    before = env.get_state()
    with pytest.raises(UnsafeCommandError, match="NaN"):
        env.step(np.full(5, np.nan, dtype=np.float32))
    assert np.array_equal(env.get_state(), before)


def test_an_unstable_simulation_raises_instead_of_going_on_from_the_scene_mujoco_reset(env, tmp_path, monkeypatch):
    from visuomotor.envs.compound_push import SimulationError

    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working directory

    obs, _ = env.reset(seed=0)
    env.step(obs["joints"])  # a normal step: no warning
    env.data.qvel[:] = 1e30  # as a blown-up contact leaves it
    with pytest.raises(SimulationError, match="went unstable"):
        env.step(obs["joints"])
    obs, _ = env.reset(seed=0)  # a reset clears MuJoCo's warnings
    env.step(obs["joints"])


def test_robot_interface(env):
    assert isinstance(env, Robot)
    env.reset(seed=0)
    assert env.control_period == pytest.approx(0.1)
    lo, hi = env.joint_limits
    assert lo.shape == hi.shape == (5,)
    sent = env.command(env.joints() + 1.0)
    assert np.allclose(sent - env.home, env.max_joint_step)
    assert env.observe()["joints"].shape == (5,)


def test_bad_reset_options_say_what_is_wrong(env):
    with pytest.raises(ValueError, match="unknown condition 'windy'"):
        env.reset(seed=0, options={"condition": "windy"})
    with pytest.raises(ValueError, match="outside the task area"):
        env.reset(seed=0, options={"position": (0.5, 0.0)})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"colour": "blue"})


def test_distractor_condition_changes_the_scene_only_in_its_condition(env):
    obs_t, _ = env.reset(seed=5, options={"condition": "trained", "position": (0.0, 0.0)})
    obs_d, _ = env.reset(seed=5, options={"condition": "distractor", "position": (0.0, 0.0)})
    assert not np.array_equal(obs_t["image"], obs_d["image"])
    visible = [g for g in env._distractor_geoms.values() if env.model.geom_rgba[g][3] > 0]
    assert len(visible) == 1
    # Outside the block's path: beyond the relocation reach, inside the camera's view.
    x = env.data.mocap_pos[env._distractor_mocap][0]
    assert 0.09 <= abs(x) <= 0.13
    shapes_and_reds = set()
    for seed in range(40):
        env.reset(seed=seed, options={"condition": "distractor"})
        for name, g in env._distractor_geoms.items():
            if env.model.geom_rgba[g][3] > 0:
                shapes_and_reds.add((name, bool(np.allclose(env.model.geom_rgba[g][:3], (0.85, 0.12, 0.10)))))
    assert {s for s, _ in shapes_and_reds} == {"box", "cylinder", "sphere"}
    assert any(red for _, red in shapes_and_reds)  # the block's colour appears...
    assert ("box", True) not in shapes_and_reds  # ...but never on the block's shape


def test_distractor_parts_split_one_scene_into_object_and_table(env):
    def scene(parts):
        opts = {"condition": "distractor", "position": (0.0, 0.0), "distractor_parts": parts}
        obs, _ = env.reset(seed=7, options=opts)
        visible = [g for g in env._distractor_geoms.values() if env.model.geom_rgba[g][3] > 0]
        return obs["image"].astype(int), visible, env.model.geom_rgba[env._table_geom].copy()

    both, vis_both, table_both = scene("both")
    obj, vis_obj, table_obj = scene("object")
    tab, vis_tab, table_tab = scene("table")
    trained, _ = env.reset(seed=7, options={"condition": "trained", "position": (0.0, 0.0)})
    assert vis_obj == vis_both and vis_tab == []  # the same object, or none
    assert np.allclose(table_tab, table_both) and not np.allclose(table_obj, table_both)  # the same table colour
    assert (obj != trained["image"]).any(axis=-1).mean() < 0.05  # only the object's pixels change
    assert (tab != trained["image"]).any(axis=-1).mean() > 0.3  # the table covers most of the view
    object_pixels = (obj != trained["image"]).any(axis=-1)
    assert np.array_equal(both[object_pixels], obj[object_pixels])  # both = the object on the changed table
    with pytest.raises(ValueError, match="distractor_parts must be one of"):
        env.reset(seed=0, options={"condition": "distractor", "distractor_parts": "lamp"})


def test_disturbed_condition_shoves_the_block_once(env):
    obs, _ = env.reset(seed=2, options={"condition": "disturbed", "position": (0.0, 0.0)})
    expert = ScriptedExpert(env, seed=2)
    xs = []
    for _ in range(120):
        obs, *_ = env.step(expert.act(obs))
        xs.append(env.block_pose()[0])
        if env.disturbed:
            break
    assert env.disturbed
    assert 0.02 - 1e-3 <= abs(xs[-1]) <= 0.04 + 1e-3
    assert expert.current_unit == "push"


def test_a_reset_option_sets_the_shove_length_of_a_disturbed_episode(env):
    """``disturb_shift`` (what ``collect --disturb-shift`` records with): a 1 cm shove, the same episode
    otherwise."""
    for shift in ((0.01, 0.01), None):
        options = {"condition": "disturbed", "position": (0.0, 0.0), "disturb_shift": shift}
        obs, _ = env.reset(seed=2, options=options)
        expert = ScriptedExpert(env, seed=2)
        for _ in range(120):
            before = env.block_pose()[0]
            obs, *_ = env.step(expert.act(obs))
            if env.disturbed:
                break
        moved = abs(env.block_pose()[0] - before)
        if shift is not None:
            assert env.disturbed and moved == pytest.approx(0.01, abs=1e-3)
        else:
            assert env.disturbed and 0.02 - 1e-3 <= moved <= 0.04 + 1e-3
    with pytest.raises(ValueError, match="0 < lo <= hi"):
        env.reset(seed=0, options={"condition": "disturbed", "disturb_shift": (0.0, 0.01)})


def test_positions_of_the_conditions():
    grid = condition_positions("trained")
    assert len(grid) == 25 and len(set(grid)) == 25
    held = condition_positions("heldout")
    assert len(held) == 25
    assert not set(held) & set(grid)
    for x, y in held:
        assert -0.04 <= x <= 0.04 and -0.04 <= y <= 0.04
        assert abs(abs(x) - DEFAULT_TASK.centre_line_half) >= DEFAULT_TASK.heldout_margin - 1e-9
    assert held == condition_positions("heldout")  # fixed list
    assert [DEFAULT_TASK.pushes_needed(y) for y in DEFAULT_TASK.grid] == [3, 3, 2, 2, 1]


def test_a_run_goes_on_from_a_set_state_without_a_jump(env):
    """The physics state holds no servo set point: after set_state the arm holds where the state put it
    (a probe or a replay that continues from a recorded state), instead of sweeping back to where the
    reset left the set point."""
    from visuomotor.envs import make_expert
    from visuomotor.runtime.rollout import rollout

    r = rollout(env, make_expert("compound-push", env), 0, {"position": (-0.04, -0.04)}, record=True)
    assert r.episode is not None and r.episode.units is not None
    t = r.episode.units[1].t_start  # the arm at rest at AT_BLOCK, far from HOME
    env.reset(seed=0, options={"position": (-0.04, -0.04)})
    env.set_state(r.episode.states[t])
    before = env.joints()
    env.step(before.astype(np.float32))  # hold
    assert np.max(np.abs(env.joints() - before)) < 0.01
    assert np.linalg.norm(env.block_pose()[:2] - r.episode.states[t][1:3]) < 0.002
