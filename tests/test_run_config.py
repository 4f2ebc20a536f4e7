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
