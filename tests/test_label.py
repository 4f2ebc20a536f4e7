"""``visuomotor label`` and task graphs as files: labels round-trip, and every bad label or graph is a
clear error naming the file, the demo and the step."""

import csv
import json
import re

import pytest

from visuomotor.cli import main
from visuomotor.data.episodes import EpisodeDataset, EpisodeWriter
from visuomotor.envs import COMPOUND_PUSH_GRAPH
from visuomotor.envs.task_graph import TaskGraph


def _unlabelled_copy(src, dst):
    """``src``'s demos without their units (as data imported from another format would be)."""
    with EpisodeDataset(src) as ds:
        episodes = list(ds)
        meta = (ds.env_id, ds.env_kwargs, ds.fps)
    with EpisodeWriter(dst, *meta, task_graph=COMPOUND_PUSH_GRAPH) as w:
        for ep in episodes:
            ep.units = None
            w.append(ep)
    return episodes


def _labels(src):
    with EpisodeDataset(src) as ds:
        return {k: ds.load(k).units for k in ds.keys}


def test_label_round_trips_from_json_and_csv_and_writes_previews(small_dataset, tmp_path, capsys):
    original = _labels(small_dataset)
    as_json = tmp_path / "units.json"
    as_json.write_text(
        json.dumps(
            {k: [{"name": u.name, "t_start": u.t_start, "t_end": u.t_end} for u in us] for k, us in original.items()}
        )
    )
    as_csv = tmp_path / "units.csv"
    with as_csv.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["demo", "name", "t_start", "t_end"])
        for k, us in original.items():
            w.writerows([k.removeprefix("demo_"), u.name, u.t_start, u.t_end] for u in us)
    for labels in (as_json, as_csv):
        data = tmp_path / f"{labels.suffix[1:]}.h5"
        _unlabelled_copy(small_dataset, data)
        assert all(us is None for us in _labels(data).values())
        assert main(["label", str(data), "--units", str(labels), "--preview", str(tmp_path / "sheets")]) == 0
        assert _labels(data) == original
        assert "labelled 4 demos" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "sheets").iterdir()) == [f"demo_{i}.png" for i in range(4)]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temporary file left


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda us: [{**us[0], "t_end": us[0]["t_end"] - 1}, *us[1:]], r"\[demo_1\]: unit 1 .* must start at"),
        (lambda us: [{**us[0], "name": "fly"}, *us[1:]], r"\[demo_1\]: unit 'fly' is not a unit"),
        (
            lambda us: [{**us[0], "name": "relocate"}, *us[1:]],
            r"\[demo_1\]: unit 0 \('relocate'\) starts in 'AT_BLOCK'",
        ),
        (lambda us: us[:-1], r"\[demo_1\]: the last unit ends at"),
    ],
)
def test_bad_labels_are_refused_naming_demo_and_step_and_the_file_is_kept(
    small_dataset, tmp_path, capsys, edit, message
):
    data = tmp_path / "d.h5"
    _unlabelled_copy(small_dataset, data)
    before = data.read_bytes()
    labels = {
        k: [{"name": u.name, "t_start": u.t_start, "t_end": u.t_end} for u in us]
        for k, us in _labels(small_dataset).items()
    }
    labels["demo_1"] = edit(labels["demo_1"])
    units = tmp_path / "units.json"
    units.write_text(json.dumps(labels))
    assert main(["label", str(data), "--units", str(units)]) == 2
    err = capsys.readouterr().err
    assert str(units) in err and re.search(message, err), err
    assert data.read_bytes() == before


def test_task_graph_files_are_validated_with_clear_errors(tmp_path):
    good = COMPOUND_PUSH_GRAPH.to_dict()
    path = tmp_path / "g.json"
    path.write_text(json.dumps(good))
    assert TaskGraph.from_file(str(path)) == COMPOUND_PUSH_GRAPH
    cases = {
        "unknown state": (
            {"units": [*good["units"][:-1], {**good["units"][-1], "to_state": "MOON"}]},
            "unknown state 'MOON'",
        ),
        "unreachable state": ({"states": [*good["states"], "ISLAND"]}, r"states \['ISLAND'\] cannot be reached"),
        "a state no unit leaves": (
            {"units": [u for u in good["units"] if u["from_state"] != "AT_BLOCK"]},
            r"no unit leaves states \['AT_BLOCK'\]",
        ),
        "not JSON": (None, r"--task-graph .*g\.json: Expecting"),
    }
    for name, (change, message) in cases.items():  # noqa: B007 (the name says which case failed)
        if change is None:
            path.write_text("{not json")
        else:
            doc = {**good, **change}
            doc.pop("constraint_pairs")
            path.write_text(json.dumps(doc))
        with pytest.raises(ValueError, match=message):
            TaskGraph.from_file(str(path))  # the case: name
    with pytest.raises(ValueError, match="cannot read it"):
        TaskGraph.from_file(str(tmp_path / "missing.json"))


def test_train_policy_checks_the_units_against_a_given_task_graph(small_dataset, small_encoder, tmp_path):
    from visuomotor.data.episodes import DatasetError
    from visuomotor.encoders import load_encoder
    from visuomotor.policies.train import load_demos

    doc = COMPOUND_PUSH_GRAPH.to_dict()
    doc.pop("constraint_pairs")
    doc["units"] = [{**u, "name": "approach_centre"} if u["name"] == "approach" else u for u in doc["units"]]
    renamed = TaskGraph.from_dict(doc)
    with pytest.raises(
        DatasetError, match=r"\[demo_0\]: .*'approach'\) is not a unit of task graph .*\(--task-graph\)"
    ):
        load_demos(str(small_dataset), load_encoder(small_encoder), renamed)
    demos, graph = load_demos(str(small_dataset), load_encoder(small_encoder), COMPOUND_PUSH_GRAPH)
    assert graph == COMPOUND_PUSH_GRAPH and len(demos) == 4
