import json

from visuomotor.cli import main
from visuomotor.demo import DemoConfig, evaluate_conditions


def test_demo_quick_runs_the_whole_pipeline(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results["conditions"]) == {"trained", "heldout", "distractor", "disturbed"}
    for v in results["conditions"].values():
        assert v["episodes"] == 5 and 0.0 <= v["success_rate"] <= 1.0
        lo, hi = v["success_ci95"]
        assert 0.0 <= lo <= v["success_rate"] <= hi <= 1.0
    for path in (
        "data.h5",
        "encoder/model.safetensors",
        "encoder/keypoints.json",
        "policy/model.safetensors",
        "policy/encoder/model.safetensors",
        "report.md",
        "analysis/pca_2d.png",
        "run_trained.mp4",
    ):
        assert (out / path).is_file(), path
    # Quality levels met by every calibration run of `demo --quick` over seeds x numerics settings
    # (docs/numerics.md): the closed-loop joint path on training positions follows the expert's
    # (time-aligned RMSE below 0.3 x that of a robot standing still; measured 0.048-0.160, a stalled policy
    # 0.4-0.7), and the policy relocates and pushes the block into the goal on at least 3 of its 5
    # trained-position episodes (measured 3-5). Whether the arm then stops within the 0.05 rad of HOME
    # that success also asks turns on the last bits at this training length (success 0-5 of 5), so
    # success is reported, not asserted.
    traj = results["trajectory"]
    assert len(traj["episodes"]) == 3 and traj["median_dtw_ratio"] < 0.3, traj
    trained = json.loads((out / "run_trained.json").read_text())["per_episode"]
    assert sum(e["final_in_goal"] for e in trained) >= 3, [(e["units"], e["final_in_goal"]) for e in trained]
    report = (out / "report.md").read_text()
    assert "| trained |" in report and "pairs in E" in report
    machine = results["conditions"]["trained"]["state_machine"]  # the state machine beside the success
    assert sum(machine["strokes_histogram"].values()) == 5 and 0.0 <= machine["undefined_share"] <= 1.0
    assert "strokes per episode" in report
    assert "| trained |" in capsys.readouterr().out

    # The evaluation ran in two worker processes; in this process the same episodes come out the same
    # (each runs on one PyTorch thread either way): the disturbed condition (its shove too), one episode.
    serial = DemoConfig(out=str(tmp_path / "serial"), quick=True, workers=1, evaluate={"episodes": 1})
    (tmp_path / "serial").mkdir()
    docs = evaluate_conditions(serial, str(out / "policy"), progress=False, conditions=("disturbed",))
    for c, doc in docs.items():
        parallel = json.loads((out / f"run_{c}.json").read_text())["per_episode"][:1]
        keys = ("seed", "position", "success", "units", "steps", "states")
        assert [{k: e[k] for k in keys} for e in doc["per_episode"]] == [{k: e[k] for k in keys} for e in parallel]
