"""The ``visuomotor`` command."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from visuomotor.envs.names import CONDITIONS, DISTRACTOR_PARTS, TASKS


def _write_json(path: str, doc: Any) -> None:
    from visuomotor.training.checkpoint import atomic_write_json  # imports torch: only when a command writes

    atomic_write_json(path, doc)


def _check_writable(flag: str, path: str | None) -> None:
    """Refuse an output that cannot be written before the run, not after it (its results would be lost)."""
    if path is None:
        return
    import tempfile

    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=Path(path).parent, prefix=".write-check."):
            pass
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot write there ({exc.strerror or exc})") from exc


#: ``run``'s exit status when the robot was stopped (a NaN or an over-long command) in any episode.
EXIT_STOPPED = 3


def _position(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, e.g. 0.02,-0.04; got {text!r}") from exc
    return x, y


def cmd_collect(argv: Sequence[str]) -> int:
    from visuomotor.cli import typed
    from visuomotor.runtime.collect import CollectConfig, collect

    config, opts = typed.parse(
        CollectConfig, typed.CollectOptions, argv, prog="visuomotor collect", description=HELP["collect"]
    )
    result = collect(config, progress=not opts.quiet, workers=opts.workers)
    print(f"wrote {result['demos']} demos ({result['steps']} steps) to {result['out']} in {result['seconds']:.1f} s")
    if result["failed"]:
        print(f"warning: the expert failed on seeds {result['failed']}; those episodes were not kept", file=sys.stderr)
    return 0


def cmd_label(args: argparse.Namespace) -> int:
    from visuomotor.data.label import label_dataset
    from visuomotor.envs.task_graph import TaskGraph

    graph = TaskGraph.from_file(args.task_graph) if args.task_graph else None
    result = label_dataset(args.file, args.units, graph, preview=args.preview)
    print(
        f"labelled {result['demos']} demos of {result['file']}"
        + (f"; previews in {args.preview}" if args.preview else "")
    )
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from visuomotor.data.inspect import demo_video, format_summary, summarize

    summary = summarize(args.file)
    print(format_summary(summary))
    if args.json:
        _write_json(args.json, summary)
    if args.video:
        print(f"video: {demo_video(args.file, args.demo, args.video)}")
    return 0


def _robot_option(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (VALUE as JSON, or a string), got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _make_robot(args: argparse.Namespace) -> Any:
    from visuomotor.runtime.robot_runner import check_robot, load_robot_factory

    factory = load_robot_factory(args.robot)
    try:
        robot = factory(**dict(args.robot_option or []))
    except TypeError as exc:
        raise ValueError(f"--robot {args.robot}: {exc}") from exc
    return check_robot(robot)


def _close(robot: Any) -> None:
    close = getattr(robot, "close", None)  # the optional hook: a robot without one has nothing to release
    if callable(close):
        close()


def cmd_run_robot(args: argparse.Namespace) -> int:
    from visuomotor.policies.runner import load_policy_folder
    from visuomotor.runtime.robot_runner import RobotRunConfig, run_robot

    if args.out is None:
        raise ValueError("run --robot needs --out DIR (the run's episodes.h5, results.json and live step logs)")
    if not Path(args.policy).is_dir():
        raise FileNotFoundError(f"--policy {args.policy!r}: no such policy folder")
    config = RobotRunConfig(
        episodes=args.episodes,
        max_steps=args.max_steps,
        settle_steps=args.settle_steps,
        realtime=not args.no_realtime,
        watchdog=args.watchdog,
        prompt=not args.no_prompt,
    )
    robot = _make_robot(args)
    try:
        policy = load_policy_folder(args.policy, float(robot.max_joint_step))
        doc = run_robot(robot, policy, config, args.out, progress=not args.quiet)
    finally:
        _close(robot)
    if args.json:
        _write_json(args.json, doc)
    rate = doc["success_rate"]
    lat = doc["control_latency_ms"] or {"median": float("nan")}
    print(
        f"{args.policy} on {args.robot}: {doc['episodes']} episodes"
        + (f", {rate * 100:.1f}% success" if rate is not None else "")
        + f", control step {lat['median']:.2f} ms median, {doc['overruns']} overruns -> {args.out}"
    )
    if doc["stopped"]:
        print(f"visuomotor run: the robot was stopped safely: {doc['stopped']}", file=sys.stderr)
        return EXIT_STOPPED
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from visuomotor.envs.task_graph import TaskGraph
    from visuomotor.runtime.record import RecordConfig, record
    from visuomotor.runtime.teleop import make_device

    config = RecordConfig(
        out=args.out,
        task_graph=args.task_graph,
        speed=args.speed,
        max_steps=args.max_steps,
        realtime=not args.no_realtime,
        overwrite=args.overwrite,
    )
    graph = TaskGraph.from_file(args.task_graph)
    robot = _make_robot(args)
    try:
        doc = record(robot, make_device(args.teleop, len(robot.joint_limits[0])), graph, config)
    finally:
        _close(robot)
    print(f"{doc['saved']} demos saved to {doc['out']} ({doc['discarded']} discarded)")
    if doc["stopped"]:
        print(f"visuomotor record: the robot was stopped safely: {doc['stopped']}", file=sys.stderr)
        return EXIT_STOPPED
    return 0


def cmd_serve_robot(args: argparse.Namespace) -> int:
    from visuomotor.runtime.socket_robot import serve_robot

    robot = _make_robot(args)
    try:
        serve_robot(robot, args.host, args.port, realtime=args.realtime, once=args.once)
    finally:
        _close(robot)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    if args.robot is not None:
        return cmd_run_robot(args)
    from visuomotor.evaluation.run import RunConfig, run_episodes

    config = RunConfig(
        policy=args.policy,
        task=args.task,
        condition=args.condition,
        episodes=args.episodes,
        seed=args.seed,
        image_size=args.image_size,
        position=args.position,
        min_pushes=args.min_pushes,
        max_pushes=args.max_pushes,
        distractor_parts=args.distractor_parts,
    )
    _check_writable("--json", args.json)
    _check_writable("--video", args.video)
    doc = run_episodes(config, video=args.video, progress=not args.quiet, json_path=args.json)
    lo, hi = doc["success_ci95"]
    print(
        f"{config.policy} on {config.condition}: {doc['success_rate'] * 100:.1f}% success over {doc['episodes']} "
        f"episodes (95% CI {lo * 100:.1f}-{hi * 100:.1f}%)"
    )
    stopped = [e for e in doc["per_episode"] if e.get("stopped")]
    if stopped:
        print(
            f"visuomotor run: the robot was stopped in {len(stopped)} of {doc['episodes']} episodes "
            f"(first, seed {stopped[0]['seed']}: {stopped[0]['stopped']})",
            file=sys.stderr,
        )
        return EXIT_STOPPED
    return 0


def cmd_train_encoder(argv: Sequence[str]) -> int:
    from visuomotor.cli import typed
    from visuomotor.encoders.train import EncoderTrainConfig, train_encoder

    config, opts = typed.parse(
        EncoderTrainConfig,
        typed.EncoderOptions,
        argv,
        prog="visuomotor train-encoder",
        description=HELP["train-encoder"],
        aliases=typed.ALIASES["train-encoder"],
    )
    result = train_encoder(config, resume=opts.resume, progress=not opts.quiet)
    kept = f", kept points {result['kept_points']}" if result["kept_points"] else ""
    print(
        f"{config.model} encoder -> {result['out']}: best epoch {result['best_epoch']}, val loss "
        f"{result['best_val_loss']:.5f}, {result['feature_dim']} features{kept}, {result['seconds']:.0f} s"
    )
    return 0


def cmd_evaluate_encoder(args: argparse.Namespace) -> int:
    from visuomotor.evaluation.encoder_eval import evaluate_encoder, format_encoder_eval

    doc = evaluate_encoder(args.encoder, args.data, fit_data=args.fit_data, video=args.video)
    print(format_encoder_eval(doc))
    if args.json:
        _write_json(args.json, doc)
    return 0


def policy_config(argv: Sequence[str]) -> tuple[Any, Any]:
    """``train-policy``'s :class:`PolicyTrainConfig` and options from its command line."""
    from visuomotor.cli import typed
    from visuomotor.policies.train import PolicyTrainConfig

    return typed.parse(
        PolicyTrainConfig,
        typed.PolicyOptions,
        argv,
        prog="visuomotor train-policy",
        description=HELP["train-policy"],
        aliases=typed.ALIASES["train-policy"],
    )


def cmd_train_policy(argv: Sequence[str]) -> int:
    from visuomotor.policies.train import train_policy

    config, opts = policy_config(argv)
    r = train_policy(config, resume=opts.resume, progress=not opts.quiet)
    print(
        f"policy ({config.effective_constraint}) -> {r['out']}: best epoch {r['best_epoch']}, val loss "
        f"{r['best_val_loss']:.4f}, decoding threshold {r['decoding']['threshold']:.3f}, {r['seconds']:.0f} s"
    )
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from visuomotor.evaluation.analyze import analyze

    doc = analyze(args.policy, args.data, args.out)
    d = doc["distances"]
    print(
        f"mean ||H_p(T) - H_q(0)||: pairs in E {d['in_E']:.3f}, pairs not in E {d['not_in_E']:.3f} "
        f"(ratio {d['ratio']:.2f}); figures in {args.out}"
    )
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    if args.pipeline == "spatial-rl":
        from visuomotor.rl.demo import RLDemoConfig, run_rl_demo, table

        if args.preset != "default":
            raise ValueError("demo --preset applies to the attractor pipeline; spatial-rl takes RLDemoConfig's")
        out = args.out if args.out is not None else "runs/demo_rl"
        results = run_rl_demo(RLDemoConfig(out=out, quick=args.quick, seed=args.seed))
        print(table(results))
        print(f"report: {Path(out) / 'report.md'}")
        return 0
    from visuomotor.demo import DemoConfig, run_demo, success_table

    if args.out is None:
        args.out = "runs/demo"

    config = DemoConfig(
        out=args.out,
        quick=args.quick,
        preset=args.preset,
        seed=args.seed,
        workers=args.workers,
        overwrite=args.overwrite,
    )
    run_demo(config)
    results = json.loads((Path(args.out) / "results.json").read_text())
    print(success_table(results))
    print(f"report: {Path(args.out) / 'report.md'}")
    return 0


def _peek(argv: Sequence[str], flag: str) -> str | None:
    """The value of the last ``flag VALUE`` / ``flag=VALUE`` in ``argv`` (``None`` when absent)."""
    value = None
    for i, tok in enumerate(argv):
        if tok == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif tok.startswith(flag + "="):
            value = tok.partition("=")[2]
    return value


def rl_config(argv: Sequence[str]) -> tuple[Any, Any]:
    """``rl``'s :class:`RLConfig` (the ``--env``'s preset under the flags) and options."""
    from visuomotor.cli import typed
    from visuomotor.configs import load_preset, preset_names
    from visuomotor.rl.config import RLConfig

    env = _peek(argv, "--env")
    if env is None and _peek(argv, typed.CONFIG_FLAG) is not None:
        env = typed.load_config_file(str(_peek(argv, typed.CONFIG_FLAG)), RLConfig).get("env")
    env = env if env is not None else RLConfig.env
    preset = load_preset("rl", env) if env in preset_names("rl") else {}
    return typed.parse(
        RLConfig,
        typed.RLOptions,
        argv,
        prog="visuomotor rl",
        description=HELP["rl"],
        defaults={**preset, "env": env, "out": typed.tyro.MISSING},
        set_flag=True,
    )


def cmd_rl(argv: Sequence[str]) -> int:
    from visuomotor.rl.pipeline import JSON_KEYS, run_rl

    config, opts = rl_config(argv)
    doc = run_rl(
        config,
        encoder_dir=opts.encoder,
        video=opts.video,
        progress=not opts.quiet,
        oracle_iterations=opts.stage1_iterations,
        image_rollouts=opts.image_rollouts,
    )
    d = doc["final_distance_cm"]
    print(
        f"rl {config.env} {config.state}: final distance {d['mean']:.2f} +- {d['std']:.2f} cm over "
        f"{config.test_rollouts} test rollouts x {config.initial_conditions} conditions, "
        f"{doc['trials_per_condition']} trials per condition -> {config.out}"
    )
    if doc.get("unseen", {}).get("positions"):
        u = doc["unseen"]
        who = "the policy" if doc.get("gps") else "the nearest condition's controller"
        print(f"  held-out object positions ({who}): {u['mean_cm']:.2f} +- {u['std_cm']:.2f} cm")
    if opts.json:
        _write_json(opts.json, {**{k: doc[k] for k in JSON_KEYS}, **doc})
    return 0


#: The commands whose flags are generated from their typed configs (cli/typed.py), with their help.
HELP = {
    "collect": "record expert demonstrations into an HDF5 episode file",
    "train-encoder": "train an image encoder (CAE or spatial autoencoder)",
    "train-policy": "train the multiple-attractor LSTM on unit-labelled demos",
    "rl": "trajectory-centric RL (linear-Gaussian controllers, GMM-prior dynamics, LQR)",
}
TYPED = {"collect": cmd_collect, "train-encoder": cmd_train_encoder, "train-policy": cmd_train_policy, "rl": cmd_rl}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="visuomotor", description=__doc__)
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", required=True)
    for name, text in HELP.items():  # generated from their typed configs (cli/typed.py): listed here
        sub.add_parser(name, help=text, add_help=False)

    i = sub.add_parser("inspect", help="summary and video of an episode file")
    i.add_argument("file")
    i.add_argument("--json", help="write the summary as JSON here")
    i.add_argument("--video", help="write a video (.mp4 or .gif) of one demo here")
    i.add_argument("--demo", type=int, default=0, help="which demo --video shows")
    i.set_defaults(func=cmd_inspect)

    lb = sub.add_parser("label", help="add or replace the unit labels of an episode file (docs/data.md)")
    lb.add_argument("file")
    lb.add_argument("--units", required=True, help="labels: a .json or .csv file (demo, name, t_start, t_end)")
    lb.add_argument("--task-graph", help="the task graph as a JSON file (default: the file's own)")
    lb.add_argument("--preview", help="write one contact sheet per demo here, unit boundaries marked")
    lb.set_defaults(func=cmd_label)

    r = sub.add_parser("run", help="closed-loop evaluation episodes")
    r.add_argument(
        "--policy",
        required=True,
        help="'expert' (the scripted expert) or a policy checkpoint folder",
    )
    r.add_argument("--task", choices=sorted(TASKS), default="compound-push")
    r.add_argument("--condition", choices=CONDITIONS, default="trained")
    r.add_argument("--episodes", type=int, default=100)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--image-size", type=int, default=64)
    r.add_argument("--position", type=_position, default=None, help="fix the block start X,Y (m) for every episode")
    r.add_argument(
        "--min-pushes", type=int, default=None, help="only start positions that need at least N push strokes"
    )
    r.add_argument("--max-pushes", type=int, default=None, help="only start positions that need at most N push strokes")
    r.add_argument(
        "--distractor-parts",
        choices=DISTRACTOR_PARTS,
        default="both",
        help="distractor condition: show only the extra object or only the table colour (a diagnostic)",
    )
    r.add_argument("--json", help="write the results as JSON here")
    r.add_argument("--video", help="write a video of the first episode here")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    rr = r.add_argument_group("a robot of your own (docs/robot.md)")
    rr.add_argument(
        "--robot", metavar="MODULE:FACTORY", help="drive this Robot (e.g. my_lab.arm:make_robot) instead of --task"
    )
    rr.add_argument(
        "--robot-option", metavar="KEY=VALUE", type=_robot_option, action="append", help="keyword for the factory"
    )
    rr.add_argument("--out", help="run folder: episodes.h5, results.json, live step logs")
    rr.add_argument("--max-steps", type=int, default=300, help="end an episode not back in its start state by then")
    rr.add_argument("--settle-steps", type=int, default=5, help="steps back in the start state before an episode ends")
    rr.add_argument("--watchdog", type=float, default=1.0, help="stop the robot when an observation takes longer (s)")
    rr.add_argument("--no-realtime", action="store_true", help="do not wait for the control period (a simulator)")
    rr.add_argument("--no-prompt", action="store_true", help="do not ask for a reset between episodes")
    r.set_defaults(func=cmd_run)

    rc = sub.add_parser("record", help="teleoperated demonstrations, units marked with a key (docs/robot.md)")
    rc.add_argument("--robot", metavar="MODULE:FACTORY", required=True)
    rc.add_argument("--robot-option", metavar="KEY=VALUE", type=_robot_option, action="append")
    rc.add_argument("--teleop", required=True, help="keyboard, gamepad, spacemouse or scripted:FILE.json")
    rc.add_argument("--task-graph", required=True, help="the task graph (JSON): its units are what the keys end")
    rc.add_argument("--out", required=True, help="the HDF5 episode file")
    rc.add_argument("--speed", type=float, default=0.5, help="full deflection = this share of the step bound")
    rc.add_argument("--max-steps", type=int, default=2000, help="discard a demo longer than this")
    rc.add_argument("--no-realtime", action="store_true", help="do not wait for the control period")
    rc.add_argument("--overwrite", action="store_true", help="replace an existing file (kept until the end)")
    rc.set_defaults(func=cmd_record)

    sv = sub.add_parser("serve-robot", help="serve a Robot over TCP for run --robot on another process or machine")
    sv.add_argument("--robot", metavar="MODULE:FACTORY", default="visuomotor.envs.sim_robot:SimRobot")
    sv.add_argument("--robot-option", metavar="KEY=VALUE", type=_robot_option, action="append")
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=5555)
    sv.add_argument("--realtime", action="store_true", help="carry each command out over the control period")
    sv.add_argument("--once", action="store_true", help="exit when the first client disconnects")
    sv.set_defaults(func=cmd_serve_robot)

    ee = sub.add_parser("evaluate-encoder", help="how well an encoder's features locate the block")
    ee.add_argument("--encoder", required=True, help="encoder checkpoint folder")
    ee.add_argument("--data", required=True, help="test episode file (positions the encoder never saw)")
    ee.add_argument("--fit-data", help="episode file to fit the probe on (default: the encoder's training file)")
    ee.add_argument("--json", help="write the results as JSON here")
    ee.add_argument("--video", help="write a video with the kept feature points drawn")
    ee.set_defaults(func=cmd_evaluate_encoder)

    an = sub.add_parser("analyze", help="hidden-state PCA and attractor figures of a policy")
    an.add_argument("--policy", required=True)
    an.add_argument("--data", required=True)
    an.add_argument("--out", required=True)
    an.set_defaults(func=cmd_analyze)

    d = sub.add_parser("demo", help="the whole pipeline on the built-in task, with a report")
    d.add_argument("--out", default=None, help="run folder (default runs/demo, or runs/demo_rl for spatial-rl)")
    d.add_argument("--pipeline", choices=("attractor", "spatial-rl"), default="attractor")
    d.add_argument("--quick", action="store_true", help="a small but real run (CI): the quick preset")
    d.add_argument(
        "--preset",
        default="default",
        help="attractor pipeline: a preset of the package (default, quick) or a .json file of one",
    )
    d.add_argument("--seed", type=int, default=0)
    d.add_argument(
        "--workers",
        type=int,
        default=2,
        help="attractor pipeline: evaluation processes, one PyTorch thread each (the results do not depend on it)",
    )
    d.add_argument("--overwrite", action="store_true", help="attractor pipeline: replace a finished run in --out")
    d.set_defaults(func=cmd_demo)
    return p


def _version() -> str:
    from visuomotor import __version__

    return f"visuomotor {__version__}"


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in TYPED:
        command, run = argv[0], lambda: TYPED[command](argv[1:])
    else:
        args = build_parser().parse_args(argv)  # before any torch import: --help answers at once
        command, run = args.command, lambda: args.func(args)
    from visuomotor.training.loop import NonFiniteLossError

    try:
        return int(run() or 0)
    except (ValueError, OSError, IndexError, NonFiniteLossError) as exc:
        from visuomotor.data.episodes import DatasetError

        kind = "dataset error" if isinstance(exc, DatasetError) else "error"
        print(f"visuomotor {command}: {kind}: {exc}", file=sys.stderr)
        return 2
