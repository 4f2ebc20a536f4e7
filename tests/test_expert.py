import numpy as np
import pytest

from visuomotor.envs import CONDITIONS, condition_positions, make_task_env
from visuomotor.envs.expert import ScriptedExpert
from visuomotor.runtime.rollout import rollout


def _run(env, condition, seed, position):
    """One expert episode; also the attractor the env reports after the last command of each unit."""
    obs, info = env.reset(seed=seed, options={"condition": condition, "position": position})
    expert = ScriptedExpert(env.unwrapped, seed=seed)
    attractors = []
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(expert.act(obs))
        attractors.append(info["attractor"])
        done = term or trunc
    return info, expert.units(len(attractors)), attractors


@pytest.fixture(scope="module")
def task_env():
    e = make_task_env()
    yield e
    e.close()


@pytest.mark.slow  # ~23 s; the per-condition test stays in make test
def test_expert_succeeds_on_every_grid_position(task_env):
    failures = []
    task = task_env.unwrapped.task
    margin = ScriptedExpert(task_env.unwrapped).config.goal_margin
    for i, pos in enumerate(condition_positions("trained")):
        info, units, _ = _run(task_env, "trained", i, pos)
        if not info["is_success"]:
            failures.append(pos)
        assert info["block_pose"][1] >= task.goal_min_y + margin - 0.002  # well inside, not on the edge
        names = [u.name for u in units]
        on_line = abs(pos[0]) <= 0.005
        assert names[0] == ("approach" if on_line else "approach_relocate")
        assert names[-1] == "finish"
        assert names.count("push") == [3, 3, 2, 2, 1][i // 5]
    assert failures == []


@pytest.mark.parametrize("condition", CONDITIONS)
def test_expert_succeeds_in_each_condition_and_ends_units_in_their_attractor(task_env, condition):
    position = condition_positions(condition)[7]
    info, units, attractors = _run(task_env, condition, 11, position)
    assert info["is_success"]
    for u in units:
        assert attractors[u.t_end - 1] == u.to_state, f"{u.name} ended in {attractors[u.t_end - 1]}"
    names = [u.name for u in units]
    if condition == "disturbed":
        assert "recover" in names
        k = names.index("recover")
        assert names[k - 1] == "push" and names[k + 1] == "relocate"
    else:
        assert "recover" not in names


def test_expert_is_reproducible_and_noisy(task_env):
    a = rollout(
        task_env, ScriptedExpert(task_env.unwrapped), 5, {"condition": "trained", "position": (0.02, 0.0)}, True
    )
    b = rollout(
        task_env, ScriptedExpert(task_env.unwrapped), 5, {"condition": "trained", "position": (0.02, 0.0)}, True
    )
    c = rollout(
        task_env, ScriptedExpert(task_env.unwrapped), 6, {"condition": "trained", "position": (0.02, 0.0)}, True
    )
    assert np.array_equal(a.episode.actions, b.episode.actions)
    assert a.units == b.units
    assert a.episode.actions.shape != c.episode.actions.shape or not np.allclose(a.episode.actions, c.episode.actions)


def test_expert_commands_are_never_clamped(task_env):
    obs, info = task_env.reset(seed=3, options={"condition": "disturbed", "position": (-0.04, -0.02)})
    expert = ScriptedExpert(task_env.unwrapped, seed=3)
    done = False
    while not done:
        obs, _, term, trunc, info = task_env.step(expert.act(obs))
        assert not info["clamped"]
        done = term or trunc


@pytest.mark.slow
@pytest.mark.parametrize("condition", CONDITIONS)
def test_expert_success_rate_over_100_episodes(condition):
    from visuomotor.runtime.run import RunConfig, run_episodes

    doc = run_episodes(RunConfig(condition=condition, episodes=100), progress=False)
    assert doc["success_rate"] >= 0.99


def test_take_over_rejects_an_unknown_state(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown state 'NOWHERE'"):
        ScriptedExpert(env).take_over("NOWHERE")


def test_expert_takes_over_from_a_posture_not_its_own_without_a_jump(env):
    """A policy's wrist and last joint need not follow the expert's convention: the expert's first unit
    moves there in joint space (before the fix its first line could never meet the step limit)."""
    env.reset(seed=0, options={"condition": "trained", "position": (0.0, 0.04)})
    odd = env.home + np.array([0.0, 0.0, 0.0, 0.0, 0.3])  # last joint turned away from the first
    for _ in range(5):
        env.step(odd.astype(np.float32))
    expert = ScriptedExpert(env, seed=1)
    expert.take_over("HOME")
    prev, info, done = env.joints(), {}, False
    for _ in range(env.task.time_limit):
        q = expert.act()
        assert np.max(np.abs(q - prev)) <= expert.config.max_joint_rate + 1e-6
        prev = q
        _, _, term, trunc, info = env.step(q)
        if term or trunc:
            done = True
            break
    assert done and info["is_success"]
    assert expert.units(10**6)[0].name == "approach"


def test_an_expert_line_that_cannot_meet_the_step_limit_raises_instead_of_spinning(env):
    from visuomotor.envs.expert import ExpertPlanningError

    env.reset(seed=0)
    expert = ScriptedExpert(env)
    expert._q_cmd = env.home + np.array([0.0, 0.0, 0.0, 0.0, 0.5])  # FK ignores the last joint
    with pytest.raises(ExpertPlanningError, match="keeps joint steps under"):
        expert._line(expert._tip_cmd() + np.array([0.0, 0.01, 0.0]), "contact")


def test_stroke_settings_give_strokes_of_one_duration_and_a_longer_back_off(task_env):
    """``push_time_jitter=(1, 1)``: a stroke's advance lasts ``ceil(distance / push_speed)`` steps on
    every draw (the default scales it by 0.85-1.2); ``back_off=0.02``: the paddle backs off 2 cm after
    each stroke, and the simulator's stroke count still equals the labelled pushes. Out-of-range
    settings are refused, and only compound-push's expert takes them."""
    from visuomotor.envs import expert_config, make_expert
    from visuomotor.envs.expert import ExpertConfig
    from visuomotor.evaluation.state_machine import strokes
    from visuomotor.runtime.collect import CollectConfig

    fixed = ExpertConfig(push_time_jitter=(1.0, 1.0), back_off=0.02)
    start = {"condition": "trained", "position": (0.0, -0.02)}  # a three-stroke start
    for seed in (1, 2):
        expert = make_expert("compound-push", task_env.unwrapped, fixed)
        r = rollout(task_env, expert, seed, start, record=True)
        spans = strokes(r.tips, task_env.unwrapped.task.tip_low_z, r.block_y)
        assert r.success and len(spans) == sum(u.name == "push" for u in r.units) == 3
        backs = [r.tips[b, 1] - r.tips[b : b + 8, 1].min() for _, b in spans[:-1]]
        assert min(backs) > 0.017, backs  # 2 cm, less the servo's lag
    durations = {expert._steps_for(0.053, 0.004, fixed.push_time_jitter) for _ in range(20)}
    assert durations == {14}
    default = make_expert("compound-push", task_env.unwrapped)
    assert len({default._steps_for(0.053, 0.004) for _ in range(20)}) > 2
    with pytest.raises(ValueError, match="back_off"):
        ExpertConfig(back_off=0.1)
    with pytest.raises(ValueError, match="push_time_jitter"):
        ExpertConfig(push_time_jitter=(1.2, 1.0))
    with pytest.raises(ValueError, match="compound-push"):
        CollectConfig(out="x.h5", task="fetch-push", back_off=0.02)
    assert expert_config("compound-push", None, None, "X") is None
