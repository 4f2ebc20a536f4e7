"""The closed-loop state-machine figures: strokes counted from the simulator's paddle, READY decoded
between strokes, the undefined share, the edit distance; in ``run --json`` and the demo's report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from visuomotor.cli import main
from visuomotor.envs import make_expert, make_task_env
from visuomotor.evaluation.state_machine import edit_distance, ready_between, strokes
from visuomotor.runtime.rollout import rollout


@pytest.mark.parametrize(
    ("condition", "position"),
    [("trained", (-0.04, -0.04)), ("disturbed", (0.02, 0.02))],  # three strokes after a relocation; a shove
)
def test_the_strokes_counted_from_the_paddle_are_the_experts_labelled_pushes(condition, position):
    env = make_task_env()
    try:
        r = rollout(env, make_expert("compound-push", env.unwrapped), 1, {"condition": condition, "position": position})
    finally:
        env.close()
    assert r.success and r.strokes is not None
    pushes = [u for u in r.units if u.name == "push"]
    assert len(r.strokes) == len(pushes) >= 1
    for (first, last), unit in zip(r.strokes, pushes, strict=True):  # each stroke ends inside its push unit
        assert first < last and unit.t_start <= last <= unit.t_end
    assert r.summary()["strokes"] == len(pushes)


def test_strokes_need_a_back_off_and_ignore_lifts_and_sideways_moves():
    low, y = 0.02, np.r_[np.linspace(-0.08, -0.03, 10), np.full(3, -0.03)]
    one = np.c_[np.zeros_like(y), y, np.full_like(y, low)]
    assert strokes(one, low) == [(0, 9)]
    jitter = one.copy()
    jitter[10:, 1] -= 0.002  # backing off 2 mm and advancing again is not a new stroke
    jitter = np.r_[jitter, jitter[-1:] + np.array([0, 0.012, 0])]
    assert len(strokes(jitter, low)) == 1
    again = np.r_[
        one, one[-1:] + np.array([0, -0.008, 0]), one[-1:] + np.array([0, 0.03, 0])
    ]  # backs off 8 mm, pushes again
    assert len(strokes(again, low)) == 2
    lifted = again.copy()
    lifted[-2:, 2] = 0.1  # the same motion in the air (the return home) is no stroke
    assert len(strokes(lifted, low)) == 1
    sideways = again.copy()
    sideways[:, 0] = 0.05  # off the centre line (a relocation)
    assert strokes(sideways, low) == []


def test_ready_between_and_edit_distance():
    decoded = ["HOME", "undefined", "READY", "undefined", "undefined", "READY", "undefined", "undefined", "HOME"]
    assert ready_between([(2, 3), (5, 6)], decoded) == [True]  # READY at step 5, where the second begins
    assert ready_between([(2, 3), (4, 4), (6, 7)], decoded) == [False, True]
    assert edit_distance(["approach", "push", "push", "finish"], ["approach", "push", "finish"]) == 1
    assert edit_distance([], ["a", "b"]) == 2 and edit_distance(["a", "b"], ["b", "a"]) == 2
    assert edit_distance(["a", "b", "c"], ["a", "b", "c"]) == 0


def test_run_json_has_the_state_machine_figures_for_a_learned_policy(small_policy, tmp_path):
    out = tmp_path / "r.json"
    flags = ["--episodes", "1", "--json", str(out), "--expert-reference", "--quiet"]
    assert main(["run", "--policy", str(small_policy), *flags]) in (0, 3)
    doc = json.loads(out.read_text())
    machine = doc["state_machine"]
    assert {"strokes_per_episode", "strokes_histogram", "undefined_share", "edit_distance"} <= set(machine)
    (row,) = doc["per_episode"]  # the expert from the same start: its labelled units, and the distances to them
    assert row["expert_units"][0] in ("approach", "approach_relocate") and row["expert_units"][-1] == "finish"
    assert row["edit_distance"]["units"] == edit_distance(row["units"], row["expert_units"])
    assert row["edit_distance"]["env_units"] == edit_distance(row["env_units"], row["expert_units"])
    assert 0.0 <= machine["undefined_share"] <= 1.0
    assert sum(machine["strokes_histogram"].values()) == 1
    for row in doc["per_episode"]:
        assert row["strokes"] >= 0 and 0.0 <= row["undefined_share"] <= 1.0
        done, pairs = row["ready_between_strokes"]
        assert 0 <= done <= pairs == max(0, row["strokes"] - 1)


def test_jittered_starts_make_every_episode_its_own_and_the_expert_still_succeeds(tmp_path):
    env = make_task_env()
    options = {"position": (0.0, 0.0), "position_jitter": 0.003, "joint_noise": 0.01}
    try:
        starts = []
        for seed in (0, 1, 2, 0):
            _, info = env.reset(seed=seed, options=options)
            base = env.unwrapped
            starts.append((tuple(base.block_pose()[:2]), tuple(base.joints())))
            assert info["attractor"] == "HOME" and np.max(np.abs(base.block_pose()[:2])) <= 0.003
            assert 0 < np.max(np.abs(base.joints() - base.home)) <= 0.02 + 1e-9  # clipped at 2 std
        assert len(set(starts[:3])) == 3 and starts[3] == starts[0]  # its own per seed, the same again
        with pytest.raises(ValueError, match="position_jitter"):
            env.reset(seed=0, options={"position": (0.0, 0.0), "position_jitter": 0.01})
    finally:
        env.close()
    out = tmp_path / "r.json"
    varied = ["--position-jitter", "0.003", "--joint-noise", "0.01", "--episodes", "4", "--json", str(out)]
    assert main(["run", "--policy", "expert", *varied, "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["success_rate"] == 1.0 and "distinct_episodes" not in doc  # 4 of 4 distinct, all solved


def test_the_vision_probe_and_the_closed_loop_attractor_figures(small_policy, tmp_path):
    from visuomotor.runtime.probe import branch_scenes, closed_loop_analysis, format_probe, vision_probe
    from visuomotor.runtime.run import load_policy
    from visuomotor.training.loop import one_torch_thread

    env = make_task_env()
    try:
        scenes = branch_scenes(env, per_condition=1)
        # Every branch of the graph appears, each scene with the arm at rest in its unit's start state.
        assert {(s.at, s.expected) for s in scenes} >= {
            ("HOME", "approach"),
            ("HOME", "approach_relocate"),
            ("AT_BLOCK", "relocate"),
            ("READY", "push"),
            ("READY", "finish"),
        }
        # The scenes come from the expert that recorded the policy's demos: with a 2 cm back-off the
        # paddle rests in READY after a stroke 2 cm behind the block, by default 8 mm.
        from visuomotor.envs.expert import ExpertConfig

        def widest_gap(found):
            gaps = []
            for scene in found:
                if scene.at == "READY":
                    env.unwrapped.set_state(scene.state)
                    gaps.append(env.unwrapped.block_pose()[1] - env.unwrapped.tip()[1])
            return max(gaps)

        wide = branch_scenes(env, per_condition=1, expert_config=ExpertConfig(back_off=0.02))
        assert widest_gap(wide) > widest_gap(scenes) + 0.005
        policy = load_policy(str(small_policy), env)
        some = [next(s for s in scenes if s.expected == u) for u in ("approach", "push", "finish")]
        with one_torch_thread():
            probe = vision_probe(policy, env, some)
    finally:
        env.close()
    started = [u for rows in probe["confusion"].values() for r in rows.values() for u in r]
    assert set(started) <= {*policy.graph.unit_names, "stays", "none", "stopped"}
    assert sum(sum(r.values()) for rows in probe["confusion"].values() for r in rows.values()) == 3
    assert set(probe["per_attractor"]) == {"HOME", "READY"}
    assert all(0.0 <= v["follows_scene"] <= 1.0 for v in probe["per_attractor"].values())
    doc = closed_loop_analysis(str(small_policy), str(tmp_path), probe_starts=0, episodes=1)
    cl = doc["closed_loop_attractors"]
    assert cl["episodes"] == 1 and cl["steps_at_rest"] >= 1 and cl["in_E"] >= 0
    assert json.loads((tmp_path / "closed_loop.json").read_text()) == json.loads(json.dumps(doc))
    assert (tmp_path / "pca_closed_loop.png").stat().st_size > 1000
    assert "follows the scene" in format_probe({**doc, "vision_probe": probe})


def test_analyze_runs_the_probe_on_the_scenes_of_the_expert_that_recorded_the_data(
    small_policy, small_dataset, tmp_path
):
    from visuomotor.cli import main

    out = tmp_path / "an"
    argv = ["analyze", "--policy", str(small_policy), "--data", str(small_dataset), "--out", str(out)]
    assert main([*argv, "--probe-starts", "1", "--closed-loop-episodes", "0"]) == 0
    probe = json.loads((out / "closed_loop.json").read_text())["vision_probe"]
    assert set(probe["per_attractor"]) >= {"HOME", "READY"}
