"""Mirror-descent guided policy search (docs/methods.md B2, step 5): policy linearisation, S-step, checkpoints,
the GPS stage end to end, and the held-out object positions."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
import torch

from visuomotor.rl.controller import LinearGaussianController
from visuomotor.rl.gps import NeuralPolicy, PolicyConfig, PolicyPrior, linearise, load_policy, save_policy, train_policy


def _linear_policy(dx: int = 5, du: int = 2, T: int = 8, seed: int = 0) -> tuple[NeuralPolicy, np.ndarray, np.ndarray]:
    """A policy whose network is one linear layer (no time input): ``mu = W (x - m) / s + b``."""
    torch.manual_seed(seed)
    pol = NeuralPolicy(dx, du, T, PolicyConfig(time_input=False))
    pol.net = torch.nn.Linear(dx, du).double()
    rng = np.random.default_rng(seed)
    pol.set_normalisation(rng.normal(size=(50, dx)) * rng.uniform(0.5, 2.0, dx))
    W = pol.net.weight.detach().numpy() / pol.x_scale.numpy()[None]
    b = pol.net.bias.detach().numpy() - W @ pol.x_mean.numpy()
    return pol, W, b


def _means(ctrl: LinearGaussianController, X: np.ndarray) -> np.ndarray:
    return np.einsum("tux,ntx->ntu", ctrl.K, X) + ctrl.k[None]


@pytest.mark.parametrize("with_prior", [False, True])
def test_linearisation_recovers_a_linear_policy(with_prior):
    pol, W, b = _linear_policy()
    pol.set_covariance(np.diag([0.3, 0.5]))
    rng = np.random.default_rng(1)
    X = rng.normal(size=(12, 8, 5))  # N > dx: the samples alone determine the fit
    prior = PolicyPrior() if with_prior else None
    lin = linearise(pol, X, prior, rng)
    np.testing.assert_allclose(lin.K, np.broadcast_to(W, lin.K.shape), atol=1e-4)  # reg 1e-6 biases it
    np.testing.assert_allclose(lin.k, np.broadcast_to(b, lin.k.shape), atol=1e-4)
    # The covariance is the policy's own.
    np.testing.assert_allclose(lin.cov, np.broadcast_to(np.diag([0.3, 0.5]), lin.cov.shape), atol=1e-4)


def test_linearisation_with_few_samples_leans_on_the_prior():
    """With fewer samples than state dimensions a plain regression is undetermined; the prior, built from
    the policy's earlier samples, still gives the linear policy's gain."""
    pol, W, _ = _linear_policy()
    rng = np.random.default_rng(2)
    prior = PolicyPrior()
    prior.update(rng.normal(size=(20, 8, 5)), pol, rng)
    lin = linearise(pol, rng.normal(size=(3, 8, 5)), prior, rng)
    np.testing.assert_allclose(lin.K, np.broadcast_to(W, lin.K.shape), atol=1e-4)


def test_s_step_imitates_the_controllers_with_their_precision():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    T, dx, du = 10, 4, 2
    ctrls, X = [], []
    for c in range(2):
        K = np.repeat(0.5 * rng.normal(size=(1, du, dx)), T, axis=0)  # a fixed gain, a bias smooth in time
        k = np.sin(np.linspace(0, 3, T))[:, None] * rng.normal(size=(1, du)) + c
        cov = np.repeat(np.diag([0.01, 0.04])[None], T, axis=0)
        ctrls.append(LinearGaussianController(K, k, cov))
        X.append(rng.normal(size=(6, T, dx)) + c)
    pol = NeuralPolicy(dx, du, T, PolicyConfig(steps=1500, hidden=64))
    pol.set_normalisation(np.concatenate(X))

    def error() -> float:
        return float(
            np.mean([np.abs(pol.mean_actions(x) - _means(p, x)).mean() for x, p in zip(X, ctrls, strict=True)])
        )

    before = error()
    loss = train_policy(pol, X, ctrls, pol.config, rng)
    after = error()
    assert after < 0.2 * before and loss < 0.5
    # S_pi is the inverse of the mean precision: here the controllers' own covariance.
    np.testing.assert_allclose(pol.cov.numpy(), np.diag([0.01, 0.04]), rtol=1e-9)


def test_policy_checkpoint_round_trip_and_refuses_other_formats(tmp_path):
    from safetensors.torch import save_file

    from visuomotor.training.checkpoint import CheckpointError

    pol = NeuralPolicy(5, 2, 8, PolicyConfig(hidden=16))
    pol.set_normalisation(np.random.default_rng(0).normal(size=(30, 5)))
    pol.set_covariance(np.diag([0.2, 0.1]))
    folder = tmp_path / "policy"
    save_policy(folder, pol)
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]  # one format for all
    back = load_policy(folder)
    x = np.random.default_rng(1).normal(size=(3, 8, 5))
    np.testing.assert_array_equal(back.mean_actions(x), pol.mean_actions(x))
    np.testing.assert_array_equal(back.act(3, x[0, 3], np.ones(2)), pol.act(3, x[0, 3], np.ones(2)))
    doc = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**doc, "format_version": 99}))
    with pytest.raises(CheckpointError, match="format version 99"):
        load_policy(folder)
    with pytest.raises(CheckpointError, match="no policy"):
        load_policy(tmp_path / "missing")
    doc["config"]["dx"] = 6  # another network than the weights
    (folder / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="the model expects"):
        load_policy(folder)
    # A GPS folder written before the checkpoint folders (policy.json + policy.safetensors) converts on read.
    old = tmp_path / "old_gps"
    old.mkdir()
    save_file({k: v.contiguous() for k, v in pol.state_dict().items()}, str(old / "policy.safetensors"))
    meta = {"format": 1, "dx": 5, "du": 2, "T": 8, "config": {"hidden": 16}}
    (old / "policy.json").write_text(json.dumps({**meta, "config": asdict(pol.config)}))
    np.testing.assert_array_equal(load_policy(old / "policy").mean_actions(x), pol.mean_actions(x))
    assert (old / "policy" / "config.json").is_file()


@pytest.mark.slow  # ~35 s; the GPS stage test stays in make test
def test_held_out_positions_place_the_object_where_no_condition_is(tmp_path):
    from visuomotor.rl.run import config_for_env, evaluate_unseen, initial_controller
    from visuomotor.rl.state import StateBuilder
    from visuomotor.rl.tasks import SPECS, GymTask

    for env in ("Reacher-v5", "Pusher-v5"):
        spec = SPECS[env]
        conds = np.asarray(spec.conditions)
        for pos in spec.unseen:  # at least 3 cm from every training condition
            assert np.linalg.norm(conds - np.asarray(pos), axis=1).min() > 0.03
    task = GymTask("Pusher-v5")
    try:
        builder = StateBuilder(task, "oracle")
        cfg = config_for_env("Pusher-v5", out=str(tmp_path), test_rollouts=2)
        ctrls = [initial_controller(task, builder, c, cfg) for c in range(task.n_conditions)]
        starts = []
        original = task.reset

        def spy(condition, offset, seed):
            original(condition, offset, seed)
            starts.append(task.object_xy())

        task.reset = spy
        doc = evaluate_unseen(cfg, task, builder, ctrls)
    finally:
        task.close()
    assert doc["positions"] == [list(p) for p in SPECS["Pusher-v5"].unseen]
    assert np.array(doc["per_position_cm"]).shape == (3, 2)
    conds = np.asarray(SPECS["Pusher-v5"].conditions)
    for i, pos in enumerate(SPECS["Pusher-v5"].unseen):  # the nearest condition's controller ran
        dist = np.linalg.norm(conds - np.asarray(pos), axis=1)
        assert dist[doc["controller_of_condition"][i]] == pytest.approx(dist.min())
        for s in starts[2 * i : 2 * i + 2]:
            assert np.linalg.norm(s - np.asarray(pos)) <= cfg.perturbation + 1e-6


def test_gps_stage_writes_a_policy_counts_trials_and_is_reproducible(tmp_path):
    from visuomotor.cli import main

    docs, actions = [], []
    for name in ("a", "b"):
        out = tmp_path / name
        args = ["rl", "--env", "Reacher-v5", "--state", "oracle", "--gps", "--out", str(out), "--quiet"]
        args += ["--iterations", "2", "--initial-conditions", "2", "--set", "test_rollouts=2"]
        args += ["--set", "gps_iterations=3", "--set", "policy.steps=50", "--set", "policy.first_steps=100"]
        assert main([*args, "--json", str(tmp_path / f"{name}.json")]) == 0
        docs.append(json.loads((tmp_path / f"{name}.json").read_text()))
        x = np.zeros((1, 50, docs[-1]["state_dim"]))
        actions.append(load_policy(out / "gps" / "policy").mean_actions(x))
        for stage in ("controllers", "gps"):  # the learner's stage, then the policy's from its controllers
            assert (out / stage / "controllers" / "config.json").is_file() and (out / stage / "curves.png").is_file()
        cfg = json.loads((out / "gps" / "config.json").read_text())
        assert cfg["kind"] == "gps_stage" and cfg["config"]["policy"]["steps"] == 50
        assert cfg["config"]["iterations"] == 3
    doc = docs[0]
    assert json.loads((tmp_path / "a" / "results.json").read_text()) == doc  # the run's own results
    assert doc["gps"] is True and doc["trials_per_condition"] == 10 + 15  # both stages count
    assert set(doc) >= {"final_distance_cm", "trials_per_condition", "cost_per_iteration", "unseen"}
    assert set(doc["stages"]) == {"controllers", "gps"}
    assert doc["stages"]["controllers"]["trials_per_condition"] == 10
    assert len(doc["unseen"]["per_position_cm"]) == 3 and len(doc["policy_loss_per_iteration"]) == 3
    assert [h[0]["step_mult"] for h in doc["history"]] == [1.0, 1.0]  # gps_step="reset"
    # Iteration 0 samples the learner's controllers; the kept policy is one that was sampled (1 or 2).
    assert doc["kept_iteration"] in (1, 2)
    assert [h["kl_bound"] for h in doc["history"][0]] == [h["kl_bound"] for h in docs[1]["history"][0]]
    np.testing.assert_array_equal(actions[0], actions[1])
    assert doc["final_distance_cm"] == docs[1]["final_distance_cm"]
    with pytest.raises(ValueError, match="sampling"):
        PolicyConfig(sampling="both")

    # Deleting gps/ reruns GPS alone on the same controllers; gps_samples=previous starts it from the
    # learner's last rollouts too (its priors and first S-step), no trial more.
    import shutil

    from visuomotor.rl.run import load_samples

    shutil.rmtree(tmp_path / "a" / "gps")
    before = (tmp_path / "a" / "controllers" / "results.json").read_text()
    stored = load_samples(tmp_path / "a" / "controllers" / "samples.safetensors")
    assert [x.shape[:2] for x, _ in stored] == [(10, 50), (10, 50)]  # 2 iterations x 5 rollouts each
    args = ["rl", "--env", "Reacher-v5", "--state", "oracle", "--gps", "--out", str(tmp_path / "a"), "--quiet"]
    args += ["--iterations", "2", "--initial-conditions", "2", "--set", "test_rollouts=2", "--set", "gps_iterations=3"]
    args += ["--set", "policy.steps=50", "--set", "policy.first_steps=100", "--set", "gps_samples=previous"]
    assert main(args) == 0
    again = json.loads((tmp_path / "a" / "results.json").read_text())
    assert (tmp_path / "a" / "controllers" / "results.json").read_text() == before
    assert again["prior_trajectories"] == [10, 10] and again["trials_per_condition"] == 25
