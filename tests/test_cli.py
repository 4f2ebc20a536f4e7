import json
import re

import numpy as np
import pytest

from visuomotor.cli import TYPED, main
from visuomotor.data.episodes import EpisodeDataset


def test_collect_inspect_run_end_to_end(tmp_path, capsys):
    out = tmp_path / "d.h5"
    # --max-pushes 1 keeps the top row (5 positions); 1 demo each plus disturbed ones at share 0.2.
    rc = main(
        ["collect", "--out", str(out), "--demos-per-position", "1", "--max-pushes", "1", "--quiet", "--seed", "3"]
    )
    assert rc == 0
    with EpisodeDataset(out) as ds:
        assert len(ds) == 6
        seeds = [ds.load(i).seed for i in range(len(ds))]
        assert seeds == list(range(3, 9))
        conditions = [ds.load(i).reset_options["condition"] for i in range(len(ds))]
        assert conditions == ["trained"] * 5 + ["disturbed"]
        assert {tuple(ds.load(i).reset_options["position"])[1] for i in range(5)} == {0.04}

    summary_path = tmp_path / "s.json"
    video = tmp_path / "v.mp4"
    assert main(["inspect", str(out), "--json", str(summary_path), "--video", str(video), "--demo", "5"]) == 0
    printed = capsys.readouterr().out
    assert "6 demos" in printed and "recover" in printed
    summary = json.loads(summary_path.read_text())
    assert summary["demos"] == 6 and summary["unit_counts"]["push"] >= 6
    assert summary["unit_counts"]["recover"] == 1 and summary["fps"] == 10.0
    assert summary["task_graph"]["name"] == "compound-push"
    assert summary["collect_config"]["max_pushes"] == 1 and summary["collect_config"]["seed"] == 3
    assert video.stat().st_size > 1000

    run_json = tmp_path / "r.json"
    rc = main(
        [
            "run",
            "--policy",
            "expert",
            "--condition",
            "heldout",
            "--episodes",
            "3",
            "--seed",
            "4",
            "--json",
            str(run_json),
            "--quiet",
        ]
    )
    assert rc == 0
    doc = json.loads(run_json.read_text())
    keys = {"condition", "episodes", "success_rate", "success_ci95", "per_episode", "complete", "units_taken"}
    keys |= {"state_machine"}
    assert set(doc) == keys
    assert doc["complete"] is True
    assert doc["condition"] == "heldout" and doc["episodes"] == 3 and doc["success_rate"] == 1.0
    assert [e["seed"] for e in doc["per_episode"]] == [4, 5, 6]
    from visuomotor.envs import condition_positions

    held = condition_positions("heldout")
    assert [tuple(e["position"]) for e in doc["per_episode"]] == [tuple(np.round(p, 5)) for p in held[:3]]
    final = {"final_block_xy", "final_tip", "final_in_goal"}
    rows = {"seed", "position", "success", "units", "steps", "env_units", "strokes"}
    assert all(set(e) == rows | final for e in doc["per_episode"])
    for e in doc["per_episode"]:  # the expert succeeds: the block ends in the goal, the paddle at HOME
        assert e["final_in_goal"] and e["final_block_xy"][1] >= 0.08
        assert np.allclose(e["final_tip"], [0.0, -0.11, 0.12], atol=0.02)


def test_cli_errors_are_one_clear_line(tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"x" * 64)
    assert main(["inspect", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "dataset error" in err and "bad.h5" in err and "Traceback" not in err
    assert main(["run", "--policy", str(tmp_path / "nope"), "--episodes", "1"]) == 2
    assert "no such policy folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["collect", "--out", "x.h5", "--condition", "windy"])


def test_train_policy_flags_default_to_the_config_and_override_it(tmp_path):
    from visuomotor.cli import policy_config
    from visuomotor.policies.train import PolicyTrainConfig

    base = ["--data", "d.h5", "--encoder", "e", "--out", "o"]
    default, opts = policy_config(base)
    ref = PolicyTrainConfig(data="d.h5", encoder="e", out="o")
    assert default == ref and default.chain and default.feature_hold == ref.feature_hold > 0 and not opts.resume
    cfg, opts = policy_config(
        [*base, "--no-chain", "--feature-hold", "0", "--batch-size", "32", "--constraint", "single", "--resume"]
    )
    assert not cfg.chain and cfg.feature_hold == 0 and cfg.batch_size == 32 and cfg.constraint == "single"
    assert (
        opts.resume and policy_config([*base, "--lambda", "0.25"])[0].lam == 0.25
    )  # the documented spelling (docs/policy.md)
    assert policy_config([*base, "--lambda=0.5"])[0].lam == 0.5
    with pytest.raises(SystemExit):  # an option removed with its experiment is refused, not ignored
        policy_config([*base, "--chain-units", "2"])
    with pytest.raises(SystemExit):  # a choice outside the Literal
        policy_config([*base, "--constraint", "double"])
    with pytest.raises(ValueError, match="lam must be finite"):  # the config's own validation
        policy_config([*base, "--lam", "nan"])

    # --config: a JSON object of fields as the defaults, the flags over it; a run folder's config.json
    # (its "train" section) works the same, so a run can be repeated from its folder.
    (tmp_path / "c.json").write_text(json.dumps({"epochs": 7, "lam": 0.2, "data": "from_file.h5"}))
    cfg, _ = policy_config(["--config", str(tmp_path / "c.json"), "--encoder", "e", "--out", "o", "--epochs", "9"])
    assert (cfg.epochs, cfg.lam, cfg.data) == (9, 0.2, "from_file.h5")
    (tmp_path / "run.json").write_text(json.dumps({"format_version": 1, "train": {**vars(ref), "hidden": 32}}))
    assert policy_config(["--config", str(tmp_path / "run.json")])[0] == PolicyTrainConfig(
        **{**vars(ref), "hidden": 32}
    )
    (tmp_path / "bad.json").write_text(json.dumps({"epochz": 7}))
    with pytest.raises(ValueError, match="unknown setting 'epochz'"):
        policy_config([*base, "--config", str(tmp_path / "bad.json")])
    (tmp_path / "bad.json").write_text(json.dumps({"whole_episodes": "yes"}))
    with pytest.raises(ValueError, match="'whole_episodes' must be bool"):  # a JSON type, not a truthy string
        policy_config([*base, "--config", str(tmp_path / "bad.json")])


def test_rl_flags_reach_every_nested_field_with_its_type_over_the_env_preset(tmp_path, capsys):
    from visuomotor.cli import main, rl_config
    from visuomotor.rl.run import config_for_env

    base = config_for_env("Pusher-v5")
    cfg, opts = rl_config(["--out", "o", "--init-variance", "0.3", "--learner.kl-step", "2", "--samples", "7"])
    assert cfg.init_variance == 0.3 and cfg.learner.kl_step == 2.0 and isinstance(cfg.learner.kl_step, float)
    assert cfg.samples == 7 and cfg.costs.tip_object == base.costs.tip_object != 1.0  # the preset stays
    assert cfg.kp == base.kp and opts.image_rollouts == 10
    # --set FIELD=VALUE (kept for scripts) is the dotted flag; a boolean is never silently False.
    cfg, _ = rl_config(["--out", "o", "--set", "costs.target_ramp=quadratic", "--set", "gps=yes"])
    assert cfg.costs.target_ramp == "quadratic" and cfg.gps
    assert not rl_config(["--out", "o", "--gps", "--set", "gps=Off"])[0].gps
    with pytest.raises(ValueError, match="not a boolean"):
        rl_config(["--out", "o", "--set", "gps=maybe"])
    with pytest.raises(ValueError, match="unknown setting"):
        rl_config(["--out", "o", "--set", "costs.nope=1"])
    for bad in (["--samples", "many"], ["--costs.target-ramp", "linear"], ["--learner.nope", "1"]):
        with pytest.raises(SystemExit):
            rl_config(["--out", "o", *bad])
    assert rl_config(["--env", "Reacher-v5", "--out", "o"])[0] == config_for_env("Reacher-v5", out="o")
    (tmp_path / "r.json").write_text(json.dumps({"env": "Reacher-v5", "learner": {"kl_step": 0.5}}))
    cfg, _ = rl_config(["--config", str(tmp_path / "r.json"), "--out", "o"])
    assert cfg.env == "Reacher-v5" and cfg.learner.kl_step == 0.5 and cfg.kp == config_for_env("Reacher-v5").kp
    assert main(["rl", "--env", "Reacher-v5", "--out", "unused", "--set", "learner=1"]) == 2
    assert "a group of settings" in capsys.readouterr().err


def test_generated_help_lists_every_field_with_its_doc_and_default(capsys):
    """Each generated command's --help names every field of its config, with a doc line and a default."""
    import dataclasses

    from visuomotor.cli import main
    from visuomotor.demo import SECTIONS, DemoConfig
    from visuomotor.encoders.train import EncoderTrainConfig
    from visuomotor.policies.train import PolicyTrainConfig
    from visuomotor.rl.config import RLConfig
    from visuomotor.runtime.collect import CollectConfig
    from visuomotor.runtime.robot_runner import RobotRunConfig
    from visuomotor.runtime.run import RunConfig

    for command, classes, required in (
        ("collect", (CollectConfig,), True),
        ("train-encoder", (EncoderTrainConfig,), True),
        ("train-policy", (PolicyTrainConfig,), True),
        ("rl", (RLConfig,), True),
        ("run", (RunConfig, RobotRunConfig), True),
        ("demo", (DemoConfig,), False),
    ):
        with pytest.raises(SystemExit) as exit_:
            main([command, "--help"])
        assert exit_.value.code == 0
        text = capsys.readouterr().out
        for f in (f for cls in classes for f in dataclasses.fields(cls)):
            flag = "--" + f.name.replace("_", "-")
            if command == "demo" and f.name in SECTIONS:  # a preset's sections: --preset FILE or --config FILE
                assert flag + " " not in text, (command, flag)
                continue
            assert flag in text, (command, flag)
        assert "--config" in text and "(default: " in text and ("(required)" in text) == required


def test_run_flags_come_from_its_configs_and_keep_the_documented_spellings(tmp_path):
    """``run``'s flags are RunConfig's and RobotRunConfig's (one default each), ``--position X,Y`` as
    the README spells it, ``--robot-option`` repeatable, ``--config`` a JSON object of RunConfig's fields."""
    from visuomotor.cli.flags import RUN_ALIASES, RunOptions
    from visuomotor.cli.typed import parse
    from visuomotor.runtime.robot_runner import RobotRunConfig
    from visuomotor.runtime.run import RunConfig

    def run(*argv: str):
        return parse(RunConfig, RunOptions, argv, prog="run", description="", aliases=RUN_ALIASES)

    config, opts = run("--policy", "expert")
    assert config == RunConfig(policy="expert") and opts.robot_config(100) == RobotRunConfig(episodes=100)
    for spelling in (["--position", "0.02,-0.04"], ["--position=0.02,-0.04"], ["--position", "0.02", "-0.04"]):
        assert run("--policy", "p", *spelling)[0].position == (0.02, -0.04)
    config, opts = run(
        "--policy", "p", "--episodes", "3", "--robot", "m:f", "--robot-option", "a=1", "--robot-option", "b=x",
        "--max-steps", "7", "--no-realtime", "--no-prompt", "--out", "o",
    )  # fmt: skip
    assert opts.robot_option == ("a=1", "b=x") and opts.out == "o"
    assert opts.robot_config(config.episodes) == RobotRunConfig(episodes=3, max_steps=7, realtime=False, prompt=False)
    (tmp_path / "c.json").write_text(json.dumps({"policy": "p", "condition": "heldout", "episodes": 4}))
    config, _ = run("--config", str(tmp_path / "c.json"), "--episodes", "5")
    assert (config.policy, config.condition, config.episodes) == ("p", "heldout", 5)
    (tmp_path / "c.json").write_text(json.dumps({"policy": "p", "max_steps": 4}))
    with pytest.raises(ValueError, match="unknown setting 'max_steps'"):
        run("--config", str(tmp_path / "c.json"))


def test_demo_flags_are_demo_configs_fields(monkeypatch, capsys):
    import visuomotor.rl.demo as rl_demo
    from visuomotor.cli.flags import DemoFlags, DemoOptions
    from visuomotor.cli.typed import parse
    from visuomotor.demo import DemoConfig

    seen = []
    monkeypatch.setattr(rl_demo, "run_rl_demo", lambda config: seen.append(config) or {})
    monkeypatch.setattr(rl_demo, "table", lambda results: "")
    assert main(["demo", "--pipeline", "spatial-rl", "--quick", "--seed", "3"]) == 0
    assert main(["demo", "--pipeline", "spatial-rl", "--out", "elsewhere"]) == 0
    assert [(c.out, c.quick, c.seed) for c in seen] == [("runs/demo_rl", True, 3), ("elsewhere", False, 0)]

    def demo(*argv: str):
        flags, opts = parse(DemoFlags, DemoOptions, argv, prog="demo", description="")
        return flags.config(), opts

    # Each preset's sections as DemoConfig resolves them, nothing of another preset's (the flags' defaults).
    config, opts = demo("--quick", "--seed", "2", "--out", "d")
    assert config == DemoConfig(quick=True, seed=2, out="d") and opts.pipeline == "attractor"
    assert demo("--preset", "quick")[0] == DemoConfig(preset="quick") and demo()[0] == DemoConfig()
    assert demo("--task", "fetch-pick-place", "--quick")[0].preset == "fetch-pick-place-quick"


def test_run_refuses_an_output_it_cannot_write_before_running(tmp_path, capsys):
    from visuomotor.cli import main

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for flag in ("--json", "--video"):
        assert main(["run", "--policy", "expert", "--episodes", "1", flag, str(blocker / "out"), "--quiet"]) == 2
        assert f"{flag} {blocker / 'out'}: cannot write there" in capsys.readouterr().err


def test_run_keeps_every_finished_episode_when_interrupted_or_when_its_video_fails(tmp_path, monkeypatch, capsys):
    import visuomotor.runtime.run as run_module
    from visuomotor.cli import main

    real_rollout, calls = run_module.rollout, []

    def interrupted_on_the_third(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # as Ctrl-C during the third episode
        return real_rollout(*args, **kwargs)

    monkeypatch.setattr(run_module, "rollout", interrupted_on_the_third)
    out = tmp_path / "r.json"
    with pytest.raises(KeyboardInterrupt):
        main(["run", "--policy", "expert", "--episodes", "4", "--json", str(out), "--quiet"])
    doc = json.loads(out.read_text())
    assert doc["complete"] is False and doc["episodes"] == 2 and len(doc["per_episode"]) == 2
    assert [e["seed"] for e in doc["per_episode"]] == [0, 1]

    monkeypatch.setattr(run_module, "rollout", real_rollout)

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(run_module, "write_video", full_disk)
    assert (
        main(
            [
                "run",
                "--policy",
                "expert",
                "--episodes",
                "2",
                "--json",
                str(out),
                "--video",
                str(tmp_path / "v.mp4"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "No space left on device" in capsys.readouterr().err
    doc = json.loads(out.read_text())
    assert doc["complete"] is True and doc["episodes"] == 2 and len(doc["per_episode"]) == 2


def test_help_loads_no_numerics_and_importing_the_package_still_registers_the_env():
    """``visuomotor --help`` (and the hand-written commands' --help) imports neither torch, numpy, MuJoCo,
    Gymnasium nor the CLI generator (it answers at once; the generated commands' own --help import their
    configs); the environment is
    registered as soon as Gymnasium is imported, in either order."""
    import subprocess
    import sys

    heavy = ("torch", "numpy", "mujoco", "gymnasium", "tyro")
    code = (
        "import sys\nfrom visuomotor.cli import main\n"
        "for sub in ('', 'inspect', 'record'):\n"
        "    try:\n        main([sub, '--help'] if sub else ['--help'])\n"
        "    except SystemExit:\n        pass\n"
        f"print([m for m in {heavy!r} if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
    for order in (
        "import visuomotor, gymnasium as gym",
        "import gymnasium as gym, visuomotor",
        "import visuomotor.envs.fetch, gymnasium as gym, visuomotor",  # a task module first: no import cycle
    ):
        code = f"{order}\nprint(visuomotor.ENV_ID in gym.registry and 'visuomotor/FetchPush-v0' in gym.registry)"
        assert (
            subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
            == "True"
        )


def test_every_command_and_flag_the_readme_lists_exists(capsys):
    """The README's command table is what users copy: each of its commands answers --help with every
    flag the row names."""
    import re
    from pathlib import Path

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    rows = [line.split("`")[1] for line in readme.splitlines() if line.startswith("| `visuomotor ")]
    assert len(rows) >= 12
    for row in rows:
        command = row.split()[1]
        with pytest.raises(SystemExit) as exit_:
            main([command, "--help"])
        assert exit_.value.code == 0
        offered = set(re.findall(r"--[a-z0-9-]+", capsys.readouterr().out))
        assert set(re.findall(r"--[a-z0-9-]+", row)) <= offered, (
            command,
            set(re.findall(r"--[a-z0-9-]+", row)) - offered,
        )


def _flags_without_help(text: str) -> tuple[int, list[str]]:
    """How many flags a ``--help`` text lists, and those whose entry says nothing but its default (tyro's
    layout, boxed on a terminal or plain)."""
    blocks: list[list[str]] = []
    for line in text.splitlines():
        inner = line.removeprefix("│").rstrip().rstrip("│").rstrip()
        body = inner.lstrip()
        if not body or set(body) <= {"-", "─", "╭", "╮", "╰", "╯", " "}:
            continue
        if re.match(r"^--?[a-zA-Z]", body) and len(inner) - len(body) <= 3:  # a flag, not a wrapped line
            flag = body.split()[0]
            rest = re.sub(r"^(\{[^ ]*|[A-Z][A-Z ]*[A-Z]|[A-Z]+|--[a-z-]+)\s*", "", body[len(flag) :].strip())
            blocks.append([flag, rest])
        elif blocks:
            blocks[-1][1] += " " + body
    bare = [f for f, t in blocks if f != "-h," and not re.sub(r"\((default|required)[^)]*\)", "", t).strip(" ,")]
    return len(blocks), bare


@pytest.mark.parametrize("command", sorted(TYPED))
def test_every_flag_of_a_generated_command_has_a_help_line(command, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    flags, bare = _flags_without_help(capsys.readouterr().out)
    assert flags >= 8  # the layout this check reads
    assert bare == [], f"visuomotor {command}: flags without a help line"


def test_record_flags_default_to_record_config():
    """``record`` is hand-written with argparse (its parser is built without importing the runtime, for
    start-up time), so its defaults are checked against :class:`RecordConfig`'s here: one default each."""
    from visuomotor.cli import build_parser
    from visuomotor.runtime.record import RecordConfig

    args = build_parser().parse_args(
        ["record", "--robot", "m:f", "--teleop", "keyboard", "--task-graph", "g", "--out", "o"]
    )
    defaults = RecordConfig(out="o", task_graph="g")
    assert (args.speed, args.max_steps, not args.no_realtime, args.overwrite) == (
        defaults.speed,
        defaults.max_steps,
        defaults.realtime,
        defaults.overwrite,
    )
