import pytest

from visuomotor.envs.geometry import DEFAULT_TASK
from visuomotor.evaluation.run import RunConfig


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

    from visuomotor.data.collect import CollectConfig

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


def test_the_demo_records_more_disturbed_demos_after_the_default_ones_and_trains_its_encoder_on_those():
    from visuomotor.data.collect import CollectConfig
    from visuomotor.demo import DemoConfig

    demo = DemoConfig()
    plan = demo.collect_config("x").plan()
    default = CollectConfig(out="x", demos_per_position=demo.demos_per_position, seed=demo.seed).plan()
    assert demo.encoder_demos == len(default) == 94 and len(plan) == 115 and plan[:94] == default
    assert all(item["options"]["condition"] == "disturbed" for item in plan[94:])
    quick = DemoConfig(quick=True)  # collect's default share: the encoder trains on all of its 31 demos
    assert quick.encoder_demos == len(quick.collect_config("x").plan()) == 31
