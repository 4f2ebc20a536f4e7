"""Teleoperated recording with a scripted device on the simulated arm: an expert demo replayed key by
key comes out with the same units, trains a policy, and every operator mistake is caught."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import SMALL_PLAN
from visuomotor.cli import main
from visuomotor.data.episodes import EpisodeDataset
from visuomotor.envs.task_graph import COMPOUND_PUSH_GRAPH
from visuomotor.runtime.record import RecordConfig, record, resolve_unit
from visuomotor.runtime.teleop import ScriptedDevice


def _script_of(demo) -> dict:
    """The operator's inputs that replay ``demo``: its commands, a unit key at each unit's end, save."""
    t_last = demo.num_samples - 1  # rows 0..T-2 hold commands, row T-1 the final observation
    ends = {u.t_end: u.name for u in demo.units[:-1]}
    steps = []
    for t in range(t_last):
        step = {"target": demo.actions[t].astype(float).tolist()}
        if t in ends:
            step["events"] = [f"unit={ends[t]}"]
        steps.append(step)
    steps.append({"events": [f"unit={demo.units[-1].name}", "save"]})
    return {"steps": steps}


def test_a_scripted_operator_records_a_labelled_demo_that_trains_a_policy(small_dataset, small_encoder, tmp_path):
    with EpisodeDataset(small_dataset) as ds:
        demo = ds.load(1)  # trained, block at (0, 0): approach, push, finish
    script = tmp_path / "keys.json"
    script.write_text(json.dumps(_script_of(demo)))
    graph_file = tmp_path / "graph.json"
    graph_file.write_text(COMPOUND_PUSH_GRAPH.to_json())
    condition, position = SMALL_PLAN[1]
    out = tmp_path / "teleop.h5"
    args = ["record", "--robot", "visuomotor.envs.sim_robot:SimRobot", "--robot-option", f"condition={condition}"]
    args += ["--robot-option", f"position={list(position)}", "--robot-option", "seed=1"]
    args += ["--teleop", f"scripted:{script}", "--task-graph", str(graph_file), "--out", str(out), "--no-realtime"]
    assert main(args) == 0
    with EpisodeDataset(out) as ds:
        assert len(ds) == 1
        got = ds.load(0)
    assert [(u.name, u.t_start, u.t_end) for u in got.units] == [(u.name, u.t_start, u.t_end) for u in demo.units]
    assert got.num_samples == demo.num_samples
    # The same arm motion (the recorder clamps against the float32 joints it observes: rounding only).
    np.testing.assert_allclose(got.joints, demo.joints, atol=1e-4)

    from visuomotor.policies.train import PolicyTrainConfig, train_policy

    policy = tmp_path / "policy"
    train_policy(
        PolicyTrainConfig(data=str(out), encoder=str(small_encoder), out=str(policy), epochs=1, hidden=8, val_share=0),
        progress=False,
    )
    assert (policy / "model.safetensors").is_file()


def test_operator_mistakes_are_shown_and_the_recording_goes_on(tmp_path):
    from visuomotor.envs.sim_robot import SimRobot

    steps = [
        {"delta": [0, 0, 0, 0, 0], "events": ["save"]},  # nothing to save yet
        {"delta": [1, 0, 0, 0, 0], "events": ["unit=push"]},  # push does not leave HOME
        {"delta": [1, 0, 0, 0, 0]},
        {"delta": [0, 1, 0, 0, 0], "events": ["unit"]},  # two units leave HOME: which?
        {"delta": [0, 1, 0, 0, 0], "events": ["unit:1"]},  # approach
        {"delta": [0, 1, 0, 0, 0], "events": ["save"]},  # a step of no unit
        {"events": ["discard"]},
        {"delta": [-1, 0, 0, 0, 0]},
        {"events": ["unit:2", "save"]},  # approach_relocate: saved
    ]
    script = tmp_path / "keys.json"
    script.write_text(json.dumps({"steps": steps}))
    device = ScriptedDevice(script)
    robot = SimRobot()
    try:
        start = robot.observe()["joints"]
        doc = record(
            robot, device, COMPOUND_PUSH_GRAPH, RecordConfig(out=str(tmp_path / "r.h5"), task_graph="-", realtime=False)
        )
    finally:
        robot.close()
    assert doc == {"out": str(tmp_path / "r.h5"), "saved": 1, "discarded": 1, "stopped": None}
    messages = [lines[-1] for lines in device.shown]
    assert "no unit ended yet" in messages[0]
    assert "'push' does not leave HOME" in messages[1]
    assert "2 units leave HOME (approach, approach_relocate): press 1-2" in messages[3]
    assert messages[4] == "ended approach"
    assert "belong to no unit: end it before saving" in messages[5]
    with EpisodeDataset(tmp_path / "r.h5") as ds:
        saved = ds.load(0)
    assert [u.name for u in saved.units] == ["approach_relocate"] and saved.num_samples == 2
    # A full deflection moves the joint by speed x max_joint_step: 0.5 x the step bound, no more.
    np.testing.assert_allclose(saved.actions[0] - start, [-0.5 * robot.max_joint_step, 0, 0, 0, 0], atol=1e-6)
    with pytest.raises(ValueError, match="no unit 7 leaves HOME"):
        resolve_unit(COMPOUND_PUSH_GRAPH, "HOME", "unit:7")


def test_a_cartesian_robot_records_its_displacement_commands(tmp_path):
    """On a robot commanded in displacements (the simulated Fetch): a full deflection of x moves the grip
    site by speed x 5 cm (Fetch's command 0.5), an entry a command sets outright (the finger command) by
    speed x its range; the file holds the 4-wide commands as sent and the units as keyed."""
    from visuomotor.envs.fetch import FETCH_PUSH_GRAPH
    from visuomotor.envs.sim_robot import FetchSimRobot

    steps = [{"delta": [1, 0, 0, 0, 0]}, {"delta": [1, 0, 0, 0, 1], "events": ["unit"]}, {"events": ["unit"]}]
    steps += [{"delta": [0, -1, 0, 0, 0]}, {"events": ["unit=retreat", "save"]}]
    script = tmp_path / "keys.json"
    script.write_text(json.dumps({"steps": steps}))
    robot = FetchSimRobot("fetch-push")
    config = RecordConfig(out=str(tmp_path / "push.h5"), task_graph="", realtime=False)
    doc = record(robot, ScriptedDevice(script), FETCH_PUSH_GRAPH, config)
    robot.close()
    assert doc["saved"] == 1 and doc["stopped"] is None
    with EpisodeDataset(tmp_path / "push.h5") as ds:
        got = ds.load(0)
    assert [u.name for u in got.units] == ["approach", "push", "retreat"] and got.actions.shape[1] == 4
    np.testing.assert_allclose(got.actions[0], [0.5, 0.0, 0.0, -1.0], atol=1e-6)  # fingers: as they were
    np.testing.assert_allclose(got.actions[1], [0.5, 0.0, 0.0, 0.0], atol=1e-6)  # -1 + 0.5 x range 2
    np.testing.assert_allclose(got.actions[3][:3], [0.0, -0.5, 0.0], atol=1e-6)
