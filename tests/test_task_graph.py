import json

import pytest

from visuomotor.envs.task_graph import COMPOUND_PUSH_GRAPH, TaskGraph, Unit


def test_constraint_pairs_follow_from_the_graph():
    e = set(COMPOUND_PUSH_GRAPH.constraint_pairs())
    # Units ending in READY: approach, relocate, push. Units starting in READY: push, recover, finish.
    ready_in = {"approach", "relocate", "push"}
    ready_out = {"push", "recover", "finish"}
    expected = {(p, q) for p in ready_in for q in ready_out}
    expected |= {("approach_relocate", "relocate"), ("recover", "relocate")}  # AT_BLOCK
    expected |= {("finish", "approach"), ("finish", "approach_relocate")}  # HOME
    assert e == expected
    assert len(e) == 13


def test_json_round_trip_is_exact():
    text = COMPOUND_PUSH_GRAPH.to_json()
    again = TaskGraph.from_json(text)
    assert again == COMPOUND_PUSH_GRAPH
    assert again.to_json() == text
    assert json.loads(text)["constraint_pairs"][0] == list(COMPOUND_PUSH_GRAPH.constraint_pairs()[0])


def test_stored_pairs_must_agree_with_units():
    d = COMPOUND_PUSH_GRAPH.to_dict()
    d["constraint_pairs"] = d["constraint_pairs"][:-1]
    with pytest.raises(ValueError, match="disagree"):
        TaskGraph.from_dict(d)


def test_unknown_state_is_rejected_with_the_unit_named():
    with pytest.raises(ValueError, match="'jump' uses unknown state 'MOON'"):
        TaskGraph("t", ("A",), (Unit("jump", "A", "MOON"),), "A", "A")


def test_units_from_state():
    assert {u.name for u in COMPOUND_PUSH_GRAPH.units_from("READY")} == {"push", "recover", "finish"}
    with pytest.raises(KeyError, match="no unit 'fly'"):
        COMPOUND_PUSH_GRAPH.unit("fly")
