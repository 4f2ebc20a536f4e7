import numpy as np
import pytest
import torch

from visuomotor.envs import COMPOUND_PUSH_GRAPH
from visuomotor.policies.attractor_lstm import AttractorLSTM, AttractorLSTMConfig, ClosedLoopUnroll
from visuomotor.policies.runner import UNDEFINED, AttractorDecoder, AttractorPolicy, units_from_states
from visuomotor.robot import UnsafeCommandError


def _model(**kw) -> AttractorLSTM:
    torch.manual_seed(0)
    return AttractorLSTM(AttractorLSTMConfig(feature_dim=2, joint_dim=3, hidden=8, **kw))


def _batch(model, b=3, t=6, start=(0, 1, 2), end=(2, 2, 0)):
    g = torch.Generator().manual_seed(1)
    x = torch.rand(b, t + 1, 5, generator=g) * 2 - 1
    lengths = torch.tensor([t, t - 2, t - 1])[:b]
    mask = (torch.arange(t)[None] < lengths[:, None]).float()
    return {
        "x": x[:, :-1],
        "y": x[:, 1:],
        "mask": mask,
        "lengths": lengths,
        "start": torch.tensor(start[:b]),
        "end": torch.tensor(end[:b]),
    }


def test_constraint_is_zero_when_end_states_match_and_its_gradient_reaches_the_initial_states():
    model = _model(lam=1.0)
    one = _batch(model, b=1, start=(1,), end=(2,))
    _, _, final = model.rollout(one["x"], one["start"], one["lengths"])
    with torch.no_grad():  # put attractor 2 where this unit (starting from attractor 1) ends
        model.h0[2] = final[0, :8]
        model.c0[2] = final[0, 8:]
    _, m = model.loss(one)
    assert m["constraint"] == pytest.approx(0.0, abs=1e-10)
    model.zero_grad()
    loss, m = model.loss(_batch(model))
    assert m["constraint"] > 0
    loss.backward()
    for p in (model.h0, model.c0):
        assert p.grad is not None and all(p.grad[k].abs().sum() > 0 for k in range(3))


def test_no_constraint_term_for_the_none_baseline_and_one_state_for_single():
    none = _model(constraint="none")
    _, m = none.loss(_batch(none))
    assert "constraint" not in m
    single = _model(constraint="single")
    assert single.h0.shape[0] == 1 and single.state_index("READY") == 0


def test_closed_loop_training_feeds_predictions_back():
    model = _model()  # blend_joints = 0: measured joints after the first step are never read
    batch = _batch(model, b=1)
    p1, _, _ = model.rollout(batch["x"], batch["start"], batch["lengths"])
    x2 = batch["x"].clone()
    x2[:, 1:, 2:] = 99.0  # corrupt the measured joints of every step after the first
    p2, _, _ = model.rollout(x2, batch["start"], batch["lengths"])
    assert torch.allclose(p1, p2)
    x3 = batch["x"].clone()
    x3[:, 1:, :2] += 0.5  # image features are open loop: measured ones are used
    p3, _, _ = model.rollout(x3, batch["start"], batch["lengths"])
    assert not torch.allclose(p1[:, 1:], p3[:, 1:])


def _unit_sequences(n: int, t: int):
    """``n`` random sequences of ``t`` steps (2 features + 3 joints), all starting and ending in state 0."""
    from visuomotor.policies.train import Sequences

    x = torch.rand(n, t + 1, 5) * 2 - 1
    zeros = torch.zeros(n, dtype=torch.long)
    return Sequences(x, torch.full((n,), t), zeros, zeros.clone(), ["u"] * n, np.zeros(n, int))


def test_joint_input_noise_is_seeded_and_reaches_only_the_joints():
    from visuomotor.policies.train import SequenceBatches

    seqs = _unit_sequences(4, 6)
    a = SequenceBatches(seqs, 2, seed=0, epoch=3, joint_noise=0.05, joint_dim=3)[1]
    b = SequenceBatches(seqs, 2, seed=0, epoch=3, joint_noise=0.05, joint_dim=3)[1]
    assert torch.equal(a["joint_noise"], b["joint_noise"]) and a["joint_noise"].shape == (2, 6, 3)
    assert "joint_noise" not in SequenceBatches(seqs, 2, seed=None, epoch=0, joint_noise=0.05, joint_dim=3)[0]
    model = _model()
    p0, _, _ = model.rollout(a["x"], a["start"], a["lengths"])
    p1, _, _ = model.rollout(a["x"], a["start"], a["lengths"], joint_noise=a["joint_noise"])
    assert torch.allclose(p0[:, 0], p1[:, 0])  # step 0 reads the measured input, no noise
    assert not torch.allclose(p0[:, 1:], p1[:, 1:])


def test_feature_hold_freezes_only_feature_inputs_over_seeded_spans():
    from visuomotor.policies.train import SequenceBatches, hold_spans

    idx = hold_spans(np.random.default_rng(0), (3, 50), 0.2, (2, 4))
    t = np.arange(50)
    assert np.all(idx <= t) and np.all(idx[:, 0] == 0) and np.any(idx != t)
    # a held step shows what the step before it showed
    for row in idx:
        for k in np.nonzero(row != t)[0]:
            assert row[k] == row[k - 1]
    assert np.array_equal(hold_spans(np.random.default_rng(0), (3, 50), 0.0, (2, 4)), np.tile(t, (3, 1)))

    seqs = _unit_sequences(4, 30)
    hold = {"feature_dim": 2, "feature_hold": 0.3, "feature_hold_steps": (3, 6)}
    a = SequenceBatches(seqs, 2, seed=0, epoch=1, **hold)[0]
    b = SequenceBatches(seqs, 2, seed=0, epoch=1, **hold)[0]
    plain = SequenceBatches(seqs, 2, seed=0, epoch=1)[0]
    assert torch.equal(a["x"], b["x"])  # seeded: a resumed run sees the same batches
    assert torch.equal(a["x"][..., 2:], plain["x"][..., 2:])  # joints untouched
    assert torch.equal(a["y"], plain["y"])  # targets stay measured
    assert not torch.equal(a["x"][..., :2], plain["x"][..., :2])
    diffs = (a["x"][:, 1:, :2] - a["x"][:, :-1, :2]).abs().sum(-1)
    assert (diffs == 0).float().mean() > 0.3  # frozen steps repeat the previous features exactly
    assert torch.equal(SequenceBatches(seqs, 4, seed=None, epoch=0, **hold)[0]["x"], seqs.x[:, :-1])


def test_blend_coefficient_mixes_measured_and_predicted_inputs():
    model = _model(blend_joints=0.25)
    batch = _batch(model, b=1)
    p, _, _ = model.rollout(batch["x"], batch["start"], batch["lengths"])
    # The same unrolled by hand: input = a * measured + (1 - a) * predicted, per modality.
    hc = model.initial_state(batch["start"])
    a = torch.tensor([1.0, 1.0, 0.25, 0.25, 0.25])
    inp = batch["x"][:, 0]
    for t in range(batch["x"].shape[1]):
        pred, hc = model.step(inp, hc)
        assert torch.allclose(pred, p[:, t], atol=1e-6)
        if t + 1 < batch["x"].shape[1]:
            inp = a * batch["x"][:, t + 1] + (1 - a) * pred


@pytest.mark.parametrize("residual", [True, False])
def test_step_gives_the_modules_bits_and_follows_changed_weights_and_joint_bounds(residual):
    # The control loop's step calls the LSTM cell's and the head's kernels directly, and caches the
    # joints' span: the same bits as the modules, and nothing stale after a change.
    model = _model(residual=residual)
    g = torch.Generator().manual_seed(2)
    x, h, c = torch.randn(2, 5, generator=g), torch.randn(2, 8, generator=g), torch.randn(2, 8, generator=g)
    with torch.no_grad():
        for _ in range(2):
            pred, (h1, c1) = model.step(x, (h, c))
            h2, c2 = model.cell(x, (h, c))
            out = model.head(h2)
            assert torch.equal(h1, h2) and torch.equal(c1, c2)
            assert torch.equal(pred, x + out if residual else out)
            model.head.weight.mul_(-0.5)  # an in-place change reaches the next step
        j = torch.tensor([[0.1, 0.2, 0.3]])
        model.joint_min.copy_(torch.tensor([-1.0, 0.0, 0.2]))
        model.joint_max.copy_(torch.tensor([1.0, 0.5, 0.2]))  # a zero span is clamped, as before
        expected = 2.0 * (j - model.joint_min) / (model.joint_max - model.joint_min).clamp_min(1e-6) - 1.0
        assert torch.equal(model.normalise_joints(j), expected)
        model.joint_max.fill_(2.0)
        expected = 2.0 * (j - model.joint_min) / (model.joint_max - model.joint_min).clamp_min(1e-6) - 1.0
        assert torch.equal(model.normalise_joints(j), expected)
    with pytest.raises(ValueError, match=r"x \[B, D\]"):
        model.step(x[0], (h, c))


@pytest.mark.parametrize("residual", [True, False])
def test_open_feature_unroll_equals_the_step_by_step_unroll_and_its_gradients(residual):
    # The training unroll (features' share of the gates for all steps at once) against the general
    # step-by-step one through nn.LSTMCell, with start-state and joint noise, padded lengths.
    model = _model(blend_joints=0.1, residual=residual)
    batch = _batch(model)
    g = torch.Generator().manual_seed(2)
    noise, joint_noise = torch.randn(3, 16, generator=g) * 0.1, torch.randn(3, 6, 3, generator=g) * 0.1
    grads, outs = [], []
    for unroll in (model._rollout_open_features, model._rollout_blend):
        model.zero_grad()
        h0, c0 = model.initial_state(batch["start"])
        out = unroll(batch["x"], (h0 + noise[:, :8], c0 + noise[:, 8:]), joint_noise)
        (out[0].square().sum() + out[1][:, -1].square().sum()).backward()
        outs.append(out)
        grads.append([p.grad.clone() for p in model.parameters()])
    for a, b in zip(*outs, strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    for a, b in zip(*grads, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.parametrize(("blend", "residual"), [(0.0, True), (0.3, True), (0.0, False)])
def test_hand_written_bptt_passes_gradcheck(blend, residual):
    # The closed-loop unroll's backward pass against finite differences in float64, every input that
    # takes a gradient at once (the gates, the initial state, the three weight matrices, the head bias).
    g = torch.Generator().manual_seed(3)
    b, t, n, j = 2, 5, 3, 2
    gates = torch.randn(b, t, 4 * n, generator=g, dtype=torch.float64, requires_grad=True)
    measured = torch.randn(b, t, j, generator=g, dtype=torch.float64)
    noise = 0.1 * torch.randn(b, t, j, generator=g, dtype=torch.float64)
    h0, c0 = (torch.randn(b, n, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(2))
    w_j, w_hh = (0.5 * torch.randn(k, 4 * n, generator=g, dtype=torch.float64) for k in (j, n))
    w_hj, b_hj = 0.5 * torch.randn(n, j, generator=g, dtype=torch.float64), torch.randn(j, dtype=torch.float64)
    for w in (w_j, w_hh, w_hj, b_hj):
        w.requires_grad_(True)

    def unroll(gates, h0, c0, w_j, w_hh, w_hj, b_hj):
        return ClosedLoopUnroll.apply(gates, measured, noise, h0, c0, w_j, w_hh, w_hj, b_hj, blend, residual)

    assert torch.autograd.gradcheck(unroll, (gates, h0, c0, w_j, w_hh, w_hj, b_hj))


def test_attractor_decoding_on_a_hand_made_trajectory():
    att = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    dec = AttractorDecoder(att, ("HOME", "AT_BLOCK", "READY"), threshold=1.0)
    path = [
        (0.1, 0.0),
        (3.0, 0.0),
        (9.5, 0.2),
        (10.0, 0.0),
        (5.0, 5.0),
        (0.0, 9.8),
        (0.0, 5.0),
        (0.1, 10.0),
        (0.0, 4.0),
        (0.0, 0.5),
    ]
    states = [dec(np.array(p))[0] for p in path]
    assert states == [
        "HOME",
        UNDEFINED,
        "AT_BLOCK",
        "AT_BLOCK",
        UNDEFINED,
        "READY",
        UNDEFINED,
        "READY",
        UNDEFINED,
        "HOME",
    ]
    units = units_from_states(states, COMPOUND_PUSH_GRAPH, "HOME")
    assert [u.name for u in units] == ["approach_relocate", "relocate", "push", "finish"]
    assert units[0].t_start == 1 and units[0].t_end == 3  # leaves HOME after step 0, arrives at step 2


class _Enc:
    feature_dim = 2

    def eval(self):
        return self

    def encode(self, images):
        return torch.zeros(images.shape[0], 2)


def test_runner_stops_on_nan_and_on_an_overlong_step():
    model = _model()
    dec = AttractorDecoder(model.attractors().detach().numpy(), model.config.states, 0.1)
    policy = AttractorPolicy(_Enc(), model, COMPOUND_PUSH_GRAPH, dec, max_step=0.15)
    obs = {"image": np.zeros((8, 8, 3), np.uint8), "joints": np.zeros(3, np.float32)}
    with torch.no_grad():
        model.head.bias.fill_(float("nan"))
    with pytest.raises(UnsafeCommandError, match="non-finite"):
        policy.act(obs)
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.fill_(1.0)  # predicts joints at the top of their range: a 1 rad jump
    policy.reset(0)
    with pytest.raises(UnsafeCommandError, match="rad step"):
        policy.act(obs)
    with torch.no_grad():
        model.head.bias.fill_(0.0)  # the middle of the range: 0 rad from the measured joints
    assert np.allclose(policy.act(obs), 0.0)
    assert policy.states and policy.state_sequence()


def test_train_policy_save_load_resume_run_and_analyze(small_dataset, small_encoder, tmp_path, capsys):
    import json
    import shutil

    from visuomotor.cli import main
    from visuomotor.policies.runner import load_policy_folder
    from visuomotor.policies.train import PolicyTrainConfig, train_policy

    def cfg(out, epochs):
        return PolicyTrainConfig(
            data=str(small_dataset),
            encoder=str(small_encoder),
            out=str(out),
            epochs=epochs,
            hidden=16,
            val_share=0.25,
            lr_schedule="constant",  # resuming with more epochs: a cosine schedule would stretch
        )

    train_policy(cfg(tmp_path / "straight", 4), progress=False)
    train_policy(cfg(tmp_path / "resumed", 2), progress=False)
    train_policy(cfg(tmp_path / "resumed", 4), resume=True, progress=False)
    a = load_policy_folder(tmp_path / "straight", 0.15)
    b = load_policy_folder(tmp_path / "resumed", 0.15)
    for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    folder = tmp_path / "straight"
    doc = json.loads((folder / "config.json").read_text())
    assert doc["kind"] == "policy" and doc["decoding"]["threshold"] > 0
    assert (folder / "encoder" / "model.safetensors").is_file()  # the policy folder is self-contained

    out = tmp_path / "run.json"
    assert main(["run", "--policy", str(folder), "--episodes", "1", "--json", str(out), "--quiet"]) == 0
    run = json.loads(out.read_text())
    ep = run["per_episode"][0]
    assert "states" in ep and "control_latency_ms" in run and ep["steps"] >= 1
    # A folder written before an option was removed stores it at its off value and still loads; one
    # trained with it on is refused by name.
    from visuomotor.training.checkpoint import CheckpointError, file_sha256, load_tensors, save_tensors

    old = json.loads((tmp_path / "resumed" / "config.json").read_text())
    for value, loads in ((0.0, True), (2.0, False)):
        old["config"]["arrival_weight"] = value
        (tmp_path / "resumed" / "config.json").write_text(json.dumps(old))
        if loads:
            load_policy_folder(tmp_path / "resumed", 0.15)
        else:
            with pytest.raises(CheckpointError, match=r"arrival_weight.*f1b886c"):
                load_policy_folder(tmp_path / "resumed", 0.15)
    old["config"]["arrival_weight"] = 0.0
    old["decoding"]["threshold"] = float("nan")  # every state would decode as undefined, silently
    (tmp_path / "resumed" / "config.json").write_text(json.dumps(old))
    with pytest.raises(CheckpointError, match="decoding threshold"):
        load_policy_folder(tmp_path / "resumed", 0.15)
    # The policy records its encoder's fingerprint: an encoder/ replaced after training is refused.
    swapped = tmp_path / "swapped"
    shutil.copytree(folder, swapped)
    enc_tensors = load_tensors(swapped / "encoder" / "model.safetensors")
    name = next(k for k, v in enc_tensors.items() if v.is_floating_point() and v.numel() > 1)
    enc_tensors[name] = enc_tensors[name] * 1.01
    save_tensors(swapped / "encoder" / "model.safetensors", enc_tensors)
    with pytest.raises(CheckpointError, match="not the encoder this policy was trained with"):
        load_policy_folder(swapped, 0.15)
    # NaN weights: the robot is stopped at the first step, and run says so and exits 3, not 0.

    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    tensors = load_tensors(broken / "model.safetensors")
    save_tensors(broken / "model.safetensors", {k: torch.full_like(v, float("nan")) for k, v in tensors.items()})
    doc = json.loads((broken / "config.json").read_text())  # as saved so (else its hash refuses the weights)
    doc["weights_sha256"] = file_sha256(broken / "model.safetensors")
    (broken / "config.json").write_text(json.dumps(doc))
    stopped_json = tmp_path / "stopped.json"
    assert main(["run", "--policy", str(broken), "--episodes", "1", "--json", str(stopped_json), "--quiet"]) == 3
    assert "robot was stopped in 1 of 1" in capsys.readouterr().err
    assert json.loads(stopped_json.read_text())["per_episode"][0]["stopped"]
    assert main(["analyze", "--policy", str(folder), "--data", str(small_dataset), "--out", str(tmp_path / "an")]) == 0
    an = json.loads((tmp_path / "an" / "analysis.json").read_text())
    assert an["distances"]["in_E"] >= 0 and (tmp_path / "an" / "pca_2d.png").is_file()
    assert (tmp_path / "an" / "pca_3d.png").is_file()
    assert all(v["demo_rad"] > 0 and v["ratio"] >= 0 for v in an["feature_freeze"].values())


def test_feature_freeze_probe_sees_whether_features_drive_the_motion():
    from visuomotor.evaluation.analyze import feature_freeze
    from visuomotor.policies.train import Sequences

    model = _model()
    x = torch.rand(3, 9, 5) * 2 - 1
    seqs = Sequences(
        x,
        torch.full((3,), 8),
        torch.zeros(3, dtype=torch.long),
        torch.ones(3, dtype=torch.long),
        ["push", "push", "finish"],
        np.zeros(3, int),
    )
    batch = seqs.batch(np.arange(3))
    with torch.no_grad():
        pred = model.rollout(batch["x"], batch["start"], batch["lengths"])[0]
        probe = feature_freeze(model, seqs.names, batch, pred)
        assert set(probe) == {"push", "finish"} and probe["push"]["ratio"] != 1.0
        model.cell.weight_ih[:, :2] = 0.0  # the network ignores the image: freezing it changes nothing
        pred = model.rollout(batch["x"], batch["start"], batch["lengths"])[0]
        probe = feature_freeze(model, seqs.names, batch, pred)
    assert all(v["ratio"] == 1.0 for v in probe.values())


def test_whole_episode_and_single_baselines_train(small_dataset, small_encoder, tmp_path):
    from visuomotor.policies.runner import load_policy_folder
    from visuomotor.policies.train import PolicyTrainConfig, train_policy

    for name, kw in (("whole", {"whole_episodes": True}), ("single", {"constraint": "single"})):
        train_policy(
            PolicyTrainConfig(
                data=str(small_dataset), encoder=str(small_encoder), out=str(tmp_path / name), epochs=1, hidden=8, **kw
            ),
            progress=False,
        )
        policy = load_policy_folder(tmp_path / name, 0.15)
        assert policy.model.config.constraint == ("none" if name == "whole" else "single")


def test_rest_rows_extend_only_the_last_unit_with_the_final_observation():
    from visuomotor.envs.task_graph import UnitSegment
    from visuomotor.policies.train import drop_holds, rest_at_end, start_posture

    actions = np.array([[0.0], [1.0], [2.0], [2.0], [3.0], [3.0]])  # two held rows
    demo = {
        "features": torch.arange(12.0).view(6, 2),
        "joints": torch.arange(6.0).view(6, 1),
        "actions": actions,
        "units": [UnitSegment("approach", "HOME", "READY", 0, 3), UnitSegment("finish", "READY", "HOME", 3, 6)],
        "index": 0,
    }
    out = rest_at_end(drop_holds(demo), demo, 3)
    assert len(out["features"]) == len(out["joints"]) == len(out["actions"]) == 4 + 3
    assert torch.equal(out["features"][-3:], demo["features"][-1:].expand(3, 2))  # the recorded final row
    assert torch.equal(out["joints"][-4:-3], demo["joints"][4:5])  # the kept rows come first, unchanged
    assert out["units"][0] == drop_holds(demo)["units"][0]
    assert out["units"][-1].t_end == drop_holds(demo)["units"][-1].t_end + 3 == len(out["features"])
    assert rest_at_end(demo, demo, 0) is demo
    # At the start posture instead: the joints and commands held there, the features still the final row's.
    other = {**demo, "joints": demo["joints"] + 10.0, "units": [UnitSegment("push", "READY", "READY", 0, 6)]}
    home = start_posture([other, demo], "HOME")
    assert torch.equal(home, demo["joints"][0])  # only demos that start in HOME count
    at = rest_at_end(drop_holds(demo), demo, 3, home)
    assert torch.equal(at["joints"][-3:], home[None].expand(3, 1)) and np.all(at["actions"][-3:] == 0.0)
    assert torch.equal(at["features"], out["features"]) and torch.equal(at["joints"][:-3], out["joints"][:-3])
    with pytest.raises(ValueError, match="no demo starts in 'HOME'"):
        start_posture([other], "HOME")


def _policy_folder(small_encoder, folder):
    """A policy folder as train-policy writes it (untrained weights: only the loader is under test)."""
    import shutil
    from dataclasses import asdict

    from visuomotor.encoders import load_encoder
    from visuomotor.training.checkpoint import file_sha256, save_checkpoint

    shutil.copytree(small_encoder, folder / "encoder")
    cfg = AttractorLSTMConfig(feature_dim=load_encoder(small_encoder).feature_dim, joint_dim=5, hidden=16)
    extra = {
        "encoder_sha256": file_sha256(folder / "encoder" / "model.safetensors"),
        "task_graph": COMPOUND_PUSH_GRAPH.to_dict(),
        "decoding": {"threshold": 0.1},
    }
    save_checkpoint(folder, "policy", "attractor_lstm", asdict(cfg), AttractorLSTM(cfg).state_dict(), extra)
    return folder


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("hidden 8000", r"tensor 'h0' has shape \(3, 16\), the model expects \(3, 8000\); config.json and the weights"),
        ("unknown field", r"unknown fields \[.hiden.\]"),
        ("missing field", r"bad configuration .*feature_dim"),
        ("wrong type", r"field 'hidden' must be int, got '16'"),
        ("config a list", r"a JSON object with a 'config' object"),
        ("document a list", r"a JSON object with a 'config' object"),
        ("no decoding", r"missing or malformed task_graph or decoding"),
    ],
)
def test_the_policy_loader_checks_config_json_before_allocating(small_encoder, tmp_path, case, message):
    import json
    import resource

    from visuomotor.policies.runner import load_policy_folder
    from visuomotor.training.checkpoint import CheckpointError

    folder = _policy_folder(small_encoder, tmp_path / "policy")
    assert isinstance(load_policy_folder(folder, 0.15), AttractorPolicy)  # as written, it loads
    path = folder / "config.json"
    doc = json.loads(path.read_text())
    if case == "hidden 8000":  # the LSTM's weights would be ~1.3 GB
        doc["config"]["hidden"] = 8000
    elif case == "unknown field":
        doc["config"]["hiden"] = 16
    elif case == "missing field":
        del doc["config"]["feature_dim"]
    elif case == "wrong type":
        doc["config"]["hidden"] = "16"
    elif case == "config a list":
        doc["config"] = [16]
    elif case == "document a list":
        doc = [doc]
    else:
        del doc["decoding"]
    path.write_text(json.dumps(doc))
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(CheckpointError, match=message):
        load_policy_folder(folder, 0.15)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak_kib < 200_000  # nothing large allocated
