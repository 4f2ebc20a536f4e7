"""The demo's choice among policy candidates by closed-loop validation episodes (runtime/select.py)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from visuomotor.envs import condition_positions
from visuomotor.runtime.select import PolicySelectConfig, train_and_select, validation_positions


def test_validation_starts_are_seeded_inside_the_grid_and_off_every_evaluated_start():
    a = validation_positions(40, 10000, 0.004)
    assert a == validation_positions(40, 10000, 0.004) and a != validation_positions(40, 10001, 0.004)
    test = np.array(condition_positions("trained") + condition_positions("heldout"))
    for p in a:
        assert -0.04 <= p[0] <= 0.04 and -0.04 <= p[1] <= 0.04
        assert np.min(np.linalg.norm(test - np.array(p), axis=1)) >= 0.004
    with pytest.raises(ValueError, match="candidates and episodes must be >= 1"):
        PolicySelectConfig(candidates=0)
    with pytest.raises(ValueError, match="too few starts keep it"):  # no start is 1 cm from all: refused, not a hang
        validation_positions(25, 10000, 0.01)


def test_the_candidate_with_the_most_validation_successes_becomes_the_policy(small_dataset, small_encoder, tmp_path):
    from visuomotor.policies.train import PolicyTrainConfig

    policy = PolicyTrainConfig(
        data=str(small_dataset), encoder=str(small_encoder), out=str(tmp_path / "policy"), epochs=1, hidden=8, seed=3
    )
    doc = train_and_select(policy, PolicySelectConfig(candidates=2, episodes=1), workers=2, progress=False)
    assert [c["seed"] for c in doc["candidates"]] == [3, 1003]
    for c in doc["candidates"]:
        assert c["successes"] == c["trained"] + c["disturbed"] and 0 <= c["successes"] <= 2
    best = max(c["successes"] for c in doc["candidates"])
    assert doc["chosen"] == min(c["index"] for c in doc["candidates"] if c["successes"] == best)  # ties: the lower
    root = tmp_path / "policy.candidates"
    assert json.loads((root / "candidates.json").read_text()) == doc
    chosen = (root / str(doc["chosen"]) / "model.safetensors").read_bytes()
    assert (tmp_path / "policy" / "model.safetensors").read_bytes() == chosen
    assert json.loads((root / "1" / "config.json").read_text())["train"]["seed"] == 1003
    with pytest.raises(FileExistsError, match="holds a finished checkpoint"):  # the policy is not replaced silently
        train_and_select(policy, PolicySelectConfig(candidates=2, episodes=1), progress=False)
    assert (tmp_path / "policy" / "model.safetensors").read_bytes() == chosen

    one = train_and_select(replace(policy, out=str(tmp_path / "one")), PolicySelectConfig(), progress=False)
    assert one is None and (tmp_path / "one" / "model.safetensors").is_file()  # one candidate: trained straight
    assert not (tmp_path / "one.candidates").exists()
