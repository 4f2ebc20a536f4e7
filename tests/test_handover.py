"""Demonstrations from a policy's states: the expert takes over at an attractor rest (DAgger-style)."""

import itertools
import json

import numpy as np
import pytest

from visuomotor.data.episodes import EpisodeDataset
from visuomotor.data.handover import HandoverAgent, trim_to_handover
from visuomotor.envs import make_task_env
from visuomotor.envs.expert import ScriptedExpert
from visuomotor.evaluation.rollout import rollout


def test_expert_takes_over_at_an_attractor_rest_and_only_its_part_is_kept():
    env = make_task_env()
    try:
        base = env.unwrapped
        # The first driver is an expert too (with its own noise), so the handover lands at a real rest.
        agent = HandoverAgent(base, ScriptedExpert(base, seed=5), ScriptedExpert(base), after=30)
        options = {"condition": "trained", "position": (0.0, 0.0)}
        result = rollout(env, agent, 3, options, record=True)
        h = agent.handover_step
        assert h is not None and h >= 30 and agent.handover_state in base.task_graph.states
        assert result.success and result.episode is not None
        demo = trim_to_handover(result.episode, h)
        demo.validate()
        assert demo.num_samples == result.episode.num_samples - h
        np.testing.assert_array_equal(demo.images[0], result.episode.images[h])
        assert demo.reset_options["handover_step"] == h and demo.reset_options["condition"] == "trained"
        units = demo.units
        assert units[0].t_start == 0 and units[0].from_state == agent.handover_state
        assert all(a.t_end == b.t_start and a.to_state == b.from_state for a, b in itertools.pairwise(units))
        assert units[-1].name == "finish" and units[-1].t_end == demo.num_samples
        # The state the expert took over in is the simulator's: restore row 0 and ask the task.
        env.reset(seed=3, options=options)
        base.set_state(demo.states[0])
        assert base.attractor() == agent.handover_state
    finally:
        env.close()


def test_take_over_rejects_an_unknown_state(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown state 'NOWHERE'"):
        ScriptedExpert(env).take_over("NOWHERE")


def test_collect_from_a_policy_and_train_on_extra_files(small_dataset, small_encoder, tmp_path):
    from visuomotor.cli import main
    from visuomotor.data.collect import CollectConfig
    from visuomotor.policies.train import PolicyTrainConfig, train_policy

    with pytest.raises(ValueError, match="handover_steps"):
        CollectConfig(out="x.h5", handover_steps=(0, 5))
    common = {"encoder": str(small_encoder), "epochs": 2, "hidden": 16, "val_share": 0.25}
    policy = tmp_path / "policy"
    train_policy(PolicyTrainConfig(data=str(small_dataset), out=str(policy), **common), progress=False)
    out = tmp_path / "dagger.h5"
    args = ["collect", "--out", str(out), "--from-policy", str(policy), "--max-pushes", "1"]
    args += ["--demos-per-position", "1", "--recover-share", "0", "--handover-steps", "5", "10", "--seed", "100"]
    assert main([*args, "--policy-feature-shift", "0.05", "--quiet"]) == 0
    with EpisodeDataset(out) as ds:  # a weak policy may never rest in an attractor: zero demos is allowed
        for i in range(len(ds)):
            ep = ds.load(i)
            assert ep.reset_options["handover_step"] >= 5 and ep.units[0].t_start == 0

    # Extra files keep the main file's validation split and are split on their own.
    both = tmp_path / "both"
    cfg = PolicyTrainConfig(data=str(small_dataset), out=str(both), extra_data=(str(small_dataset),), **common)
    train_policy(cfg, progress=False)
    alone = json.loads((policy / "config.json").read_text())["data"]
    doc = json.loads((both / "config.json").read_text())["data"]
    n = len(alone["train_demos"]) + len(alone["val_demos"])
    assert doc["val_demos"] == alone["val_demos"] + [n + i for i in alone["val_demos"]]
    assert doc["train_demos"] == alone["train_demos"] + [n + i for i in alone["train_demos"]]
    assert doc["train_sequences"] == 2 * alone["train_sequences"] and doc["extra"] == [str(small_dataset)]


def test_the_policy_reads_its_features_with_a_steady_seeded_offset(small_dataset, small_encoder, tmp_path, env):
    import torch

    from visuomotor.policies.runner import load_policy_folder
    from visuomotor.policies.train import PolicyTrainConfig, train_policy

    out = tmp_path / "policy"
    cfg = PolicyTrainConfig(data=str(small_dataset), encoder=str(small_encoder), out=str(out), epochs=1, hidden=16)
    train_policy(cfg, progress=False)
    policy = load_policy_folder(out, env.max_joint_step)
    inner = policy.encoder
    agent = HandoverAgent(env, policy, ScriptedExpert(env), after=5, feature_shift=0.05)
    obs, _ = env.reset(seed=3)
    image = torch.from_numpy(obs["image"]).permute(2, 0, 1)[None]
    agent.reset(3)
    first = policy.encoder.offset.clone()
    torch.testing.assert_close(policy.encoder.encode(image) - inner.encode(image), first[None])
    agent.reset(4)
    assert not torch.equal(policy.encoder.offset, first)
    agent.reset(3)
    assert torch.equal(policy.encoder.offset, first) and 0.01 < float(first.std()) < 0.15
    with pytest.raises(ValueError, match="feature_shift"):
        HandoverAgent(env, ScriptedExpert(env), ScriptedExpert(env), after=5, feature_shift=0.05)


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
