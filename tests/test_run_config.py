import pytest

from visuomotor.envs.geometry import DEFAULT_TASK
from visuomotor.runtime.run import RunConfig


def test_min_pushes_keeps_the_positions_the_composition_test_needs():
    three = RunConfig(min_pushes=3).positions()
    assert len(three) == 10 and all(DEFAULT_TASK.pushes_needed(y) == 3 for _, y in three)
    assert {y for _, y in three} == {-0.04, -0.02}
    assert RunConfig(min_pushes=3).episode_options(11)["position"] == three[1]  # episodes cycle over them
    assert len(RunConfig().positions()) == 25
    with pytest.raises(ValueError, match="min_pushes"):
        RunConfig(min_pushes=4)
    top = RunConfig(max_pushes=1).positions()
    assert len(top) == 5 and {y for _, y in top} == {0.04}
    assert len(RunConfig(condition="heldout", max_pushes=1).positions()) > 0


def test_collect_plan_shares():
    from collections import Counter

    from visuomotor.runtime.collect import CollectConfig

    plan = CollectConfig(out="x", distractor_share=0.2).plan()
    counts = Counter(item["options"]["condition"] for item in plan)
    assert counts == {"trained": 75, "disturbed": 25, "distractor": 25}  # 20% + 20% of 125
    assert [item["seed"] for item in plan] == list(range(125))
    assert len(CollectConfig(out="x").plan()) == 94  # the default: 75 + 19 disturbed, unchanged

    plan = CollectConfig(out="x", max_pushes=1, demos_per_position=5).plan()  # demo --quick's data
    assert {item["options"]["position"][1] for item in plan} == {0.04} and len(plan) == 25 + 6
    with pytest.raises(ValueError, match="leave room beside recover_share"):
        CollectConfig(out="x", recover_share=0.5, distractor_share=0.5)


def test_distractor_parts_reach_the_reset_options():
    assert "distractor_parts" not in RunConfig(condition="distractor").episode_options(0)  # JSON as before
    assert RunConfig(condition="distractor", distractor_parts="table").episode_options(3)["distractor_parts"] == "table"
    with pytest.raises(ValueError, match="distractor condition only"):
        RunConfig(condition="trained", distractor_parts="object")
    with pytest.raises(ValueError, match="must be one of"):
        RunConfig(condition="distractor", distractor_parts="lamp")


def test_the_demo_records_disturbed_demos_with_every_shove_length_and_distractor_scenes():
    """``configs/attractor/default.json``: 75 grid demos, 52 disturbed ones shoved 1-4 cm (the
    condition shoves 2-4 cm; the recoveries then show relocations of every length) and 22 in distractor
    scenes, the encoder training on all of them."""
    from collections import Counter

    from visuomotor.demo import DemoConfig

    demo = DemoConfig()
    plan = demo.collect_config("x").plan()
    counts = Counter(item["options"]["condition"] for item in plan)
    assert counts == {"trained": 75, "disturbed": 52, "distractor": 22}
    for item in plan:
        disturbed = item["options"]["condition"] == "disturbed"
        assert (item["options"].get("disturb_shift") == [0.01, 0.04]) == disturbed
    assert demo.encoder_config("x", "e").max_demos == 0
    quick = DemoConfig(quick=True)
    assert len(quick.collect_config("x").plan()) == 31 and quick.encoder_config("x", "e").max_demos == 0
    with pytest.raises(ValueError, match="0 < lo <= hi"):
        DemoConfig(collect={"disturb_shift": [0.03, 0.01]})
    with pytest.raises(ValueError, match="compound-push only"):
        DemoConfig(task="fetch-pick-place", collect={"disturb_shift": [0.01, 0.04]})


def test_the_demo_presets_resolve_to_the_settings_its_figures_were_measured_with(tmp_path):
    """``configs/attractor/default.json`` and ``quick.json`` give every stage exactly the settings the
    documented figures came from, ``train-policy``'s own defaults are the full demo's policy, and a bad
    preset is refused before anything runs."""
    import json

    from visuomotor.demo import DemoConfig
    from visuomotor.policies.train import PolicyTrainConfig

    full, quick = DemoConfig(), DemoConfig(quick=True)
    expected = [
        (full, (3, 0.35, None), ("spatial", 5, 0, True, 3), (300, 8, 10, "start", 0.1), 100),
        (quick, (5, 0.2, 1), ("spatial", 4, 0, False, 1), (600, 32, 20, "start", 0.03), 5),
    ]
    for demo, collect, encoder, policy, episodes in expected:
        c = demo.collect_config("d.h5")
        assert (c.demos_per_position, c.recover_share, c.max_pushes) == collect and c.seed == 0
        e = demo.encoder_config("d.h5", "e")
        assert (e.model, e.epochs, e.max_demos, e.sprites, e.candidates) == encoder and e.colour_jitter == 0.1
        p = demo.policy_config("d.h5", "e", "p")
        assert (p.epochs, p.batch_size, p.rest_steps, p.rest_posture, p.lam) == policy and p.input_noise == 0.02
        r = demo.run_config("p", "trained")
        assert (r.episodes, r.max_pushes) == (episodes, collect[2])
    assert full.policy_config("d", "e", "p") == PolicyTrainConfig(data="d", encoder="e", out="p", overwrite=True)
    assert DemoConfig(preset="quick").policy_config("d", "e", "p") == quick.policy_config("d", "e", "p")
    assert (full.select_config().candidates, quick.select_config().candidates) == (3, 1)
    resolved = full.resolved(tmp_path)
    assert resolved["policy"]["lam"] == 0.1 and resolved["evaluate"]["episodes"] == 100
    assert resolved["select"] == {"candidates": 3, "episodes": 25, "seed": 10000, "min_distance": 0.004}
    # The run folder's config.json replays the run: read back, it resolves to itself (a JSON round trip),
    # and it never replaces a finished run unless asked.
    stored = json.loads(json.dumps(resolved))
    assert stored["overwrite"] is False
    assert json.loads(json.dumps(DemoConfig(**stored).resolved(tmp_path))) == stored
    moved = DemoConfig(**{**stored, "out": str(tmp_path / "again")}).resolved(tmp_path / "again")
    assert moved["policy"]["data"] == str(tmp_path / "again" / "data.h5") and moved["policy"]["lam"] == 0.1
    again = DemoConfig(**{**stored, "seed": 1}).resolved(tmp_path)  # the same run with another seed
    assert {again[s]["seed"] for s in ("collect", "encoder", "policy", "evaluate")} == {1}
    assert again["select"]["seed"] == stored["select"]["seed"]  # the validation episodes' own seed
    with pytest.raises(ValueError, match="sets max_pushes 2, the collection's is None"):
        DemoConfig(evaluate={"max_pushes": 2})
    own = tmp_path / "mine.json"
    own.write_text(json.dumps({"policy": {"epochs": 7}, "evaluate": {"episodes": 3}}))
    mine = DemoConfig(preset=str(own))
    assert mine.policy_config("d", "e", "p").epochs == 7 and mine.episodes == 3
    with pytest.raises(ValueError, match="no attractor preset 'fast'"):
        DemoConfig(preset="fast")
    with pytest.raises(ValueError, match="chosen on compound-push's starts"):
        DemoConfig(task="fetch-pick-place", select={"candidates": 2})
    own.write_text(json.dumps({"polcy": {}}))
    with pytest.raises(ValueError, match="unknown sections"):
        DemoConfig(preset=str(own))
    own.write_text(json.dumps({"policy": {"lamda": 0.1}}))
    with pytest.raises(ValueError, match=r"section 'policy': unknown fields \['lamda'\]"):
        DemoConfig(preset=str(own))


@pytest.mark.parametrize(
    ("build", "field"),
    [
        ("PolicyTrainConfig(data='d', encoder='e', out='o', input_noise=float('nan'))", "input_noise"),
        ("PolicyTrainConfig(data='d', encoder='e', out='o', lam=float('nan'))", "lam"),
        ("PolicyTrainConfig(data='d', encoder='e', out='o', seed=-1)", "seed"),
        ("CollectConfig(out='x', seed=-1)", "seed"),
        ("RunConfig(seed=-1)", "seed"),
        ("EncoderTrainConfig(data='d', out='o', points=0)", "points"),
        ("EncoderTrainConfig(data='d', out='o', lr=float('nan'))", "lr"),
        ("RLConfig(seed=-1)", "seed"),
    ],
)
def test_settings_that_would_be_silently_wrong_are_refused_by_name(build, field):
    """NaN passes every ``<`` check and a negative seed breaks the per-episode seeds only later: the typed
    configs refuse both when they are built, naming the field."""
    from visuomotor.encoders.train import EncoderTrainConfig
    from visuomotor.policies.train import PolicyTrainConfig
    from visuomotor.rl.run import RLConfig
    from visuomotor.runtime.collect import CollectConfig
    from visuomotor.runtime.run import RunConfig

    names = {c.__name__: c for c in (EncoderTrainConfig, RunConfig, PolicyTrainConfig, RLConfig, CollectConfig)}
    with pytest.raises(ValueError, match=field):
        eval(build, {**names, "float": float})


def test_a_refused_collect_leaves_no_file_behind(tmp_path, capsys):
    from visuomotor.cli import main

    out = tmp_path / "d.h5"
    assert main(["collect", "--out", str(out), "--seed", "-1", "--quiet"]) == 2
    assert "seed" in capsys.readouterr().err and not out.exists()


def test_a_finished_demo_run_is_replaced_only_with_overwrite(tmp_path, capsys):
    from visuomotor.cli import main

    (tmp_path / "results.json").write_text("{}")
    assert main(["demo", "--quick", "--out", str(tmp_path)]) == 2
    assert "holds a finished demo run; pass --overwrite" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]  # nothing touched


def test_the_fetch_preset_records_distractor_scenes_and_its_encoder_trains_on_them():
    """``configs/attractor/fetch-pick-place.json``: a fifth of the demos in distractor scenes (docs/fetch.md:
    without them the distractor condition's colours and object were what the policy missed), 35% of the
    rest disturbed, every demo in the encoder's training set, three encoder candidates."""
    from collections import Counter

    from visuomotor.demo import DemoConfig

    demo = DemoConfig(task="fetch-pick-place")
    plan = demo.collect_config("d.h5").plan()
    counts = Counter(item["options"]["condition"] for item in plan)
    assert (
        counts == {"trained": 27, "disturbed": 21, "distractor": 12} and demo.encoder_config("d.h5", "e").max_demos == 0
    )
    assert demo.encoder_config("d.h5", "e").candidates == 3
    assert demo.run_config("p", "distractor").episodes == 100


def test_every_task_the_demo_offers_has_both_presets():
    """``demo --task T`` and ``demo --task T --quick`` resolve for every task the flag offers (fetch-push's
    presets are pick-and-place's with its own task), each stage on that task."""
    from typing import get_args

    from visuomotor.demo import DemoConfig
    from visuomotor.envs.names import Task

    for task in get_args(Task):
        for quick in (False, True):
            demo = DemoConfig(task=task, quick=quick)
            assert demo.collect_config("d.h5").task == task and demo.run_config("p", "trained").task == task
    push, pick = DemoConfig(task="fetch-push"), DemoConfig(task="fetch-pick-place")
    assert push.encoder_config("d", "e") == pick.encoder_config("d", "e")
    assert push.policy_config("d", "e", "p") == pick.policy_config("d", "e", "p")


def test_the_units_preset_trains_units_on_strokes_a_network_can_end():
    """``configs/attractor/units.json``: the demo's data with strokes of one duration and a 2 cm back-off,
    each unit trained as its own sequence (``chain`` off), one LSTM; its evaluation's expert (for
    ``--expert-reference``) is the one its demos came from, and the flags reach the same settings."""
    from dataclasses import replace

    from visuomotor.cli import typed
    from visuomotor.demo import DemoConfig
    from visuomotor.runtime.collect import CollectConfig

    units, default = DemoConfig(preset="units"), DemoConfig()
    c = units.collect_config("d.h5")
    assert c.push_time_jitter == (1.0, 1.0) and c.back_off == 0.02
    assert c.expert_config().push_time_jitter == (1.0, 1.0) and c.expert_config().back_off == 0.02
    assert units.run_config("p", "trained").expert_config() == c.expert_config()
    assert default.collect_config("d.h5").expert_config() is None
    assert default.run_config("p", "trained").expert_config() is None
    p = units.policy_config("d", "e", "p")
    assert p.chain is False and replace(p, chain=True) == default.policy_config("d", "e", "p")
    assert units.select_config().candidates == 1
    assert {k: v for k, v in vars(c).items() if k not in ("push_time_jitter", "back_off")} == {
        k: v for k, v in vars(default.collect_config("d.h5")).items() if k not in ("push_time_jitter", "back_off")
    }
    argv = ["--out", "d.h5", "--push-time-jitter", "1", "1", "--back-off", "0.02"]
    flags, _ = typed.parse(CollectConfig, typed.CollectOptions, argv, prog="collect", description="")
    assert flags.push_time_jitter == (1.0, 1.0) and flags.back_off == 0.02
