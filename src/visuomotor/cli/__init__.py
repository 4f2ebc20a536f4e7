"""The ``visuomotor`` command."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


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
        raise ValueError(f"--robot-option: expected KEY=VALUE (VALUE as JSON, or a string), got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _make_robot(spec: str, options: Sequence[str]) -> Any:
    from visuomotor.runtime.robot_runner import check_robot, load_robot_factory

    keywords = dict(_robot_option(o) for o in options)
    factory = load_robot_factory(spec)
    try:
        robot = factory(**keywords)
    except TypeError as exc:
        raise ValueError(f"--robot {spec}: {exc}") from exc
    return check_robot(robot)


def _close(robot: Any) -> None:
    close = getattr(robot, "close", None)  # the optional hook: a robot without one has nothing to release
    if callable(close):
        close()


def _check_not_finished(flag: str, path: str | None, overwrite: bool) -> None:
    """Refuse to start a run that would replace the finished results file ``path`` (unless ``overwrite``)."""
    if path is None or overwrite or not Path(path).is_file():
        return
    from visuomotor import jsonfile

    try:
        doc = jsonfile.read(path)
    except (OSError, ValueError):
        doc = None  # not a results file of a finished run: nothing is lost by writing it
    if isinstance(doc, dict) and doc.get("complete") is True:
        raise FileExistsError(
            f"{flag} {path} holds the results of a finished run ({doc.get('episodes')} episodes); "
            "pass --overwrite to replace it, or choose another file"
        )


def cmd_run_robot(config: Any, opts: Any) -> int:
    from visuomotor.policies.runner import load_policy_folder
    from visuomotor.runtime.robot_runner import run_robot

    if opts.out is None:
        raise ValueError("run --robot needs --out DIR (the run's episodes.h5, results.json and live step logs)")
    if not Path(config.policy).is_dir():
        raise FileNotFoundError(f"--policy {config.policy!r}: no such policy folder")
    _check_not_finished("--json", opts.json, opts.overwrite)
    robot_config = opts.robot_config(config.episodes)
    robot = _make_robot(opts.robot, opts.robot_option)
    try:
        from visuomotor.robot import command_space_of

        joints = len(robot.joint_limits[0])
        bounds = command_space_of(robot).step_bounds(joints, float(robot.max_joint_step))
        policy = load_policy_folder(config.policy, bounds)
        image = robot.observe().get("image") if callable(getattr(robot, "observe", None)) else None
        size = int(image.shape[0]) if image is not None and getattr(image, "ndim", 0) == 3 else None
        policy.check_fits(joints, getattr(robot, "task_graph", None), size, f"--robot {opts.robot}")
        doc = run_robot(robot, policy, robot_config, opts.out, progress=not opts.quiet)
    finally:
        _close(robot)
    if opts.json:
        _write_json(opts.json, doc)
    rate = doc["success_rate"]
    lat = doc["control_latency_ms"] or {"median": float("nan")}
    print(
        f"{config.policy} on {opts.robot}: {doc['episodes']} episodes"
        + (f", {rate * 100:.1f}% success" if rate is not None else "")
        + f", control step {lat['median']:.2f} ms median, {doc['overruns']} overruns -> {opts.out}"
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
    robot = _make_robot(args.robot, args.robot_option or [])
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
    from visuomotor.runtime.socket_robot import RobotServer, is_loopback, read_token

    loopback = is_loopback(args.host)
    if args.insecure and not loopback:
        raise ValueError(f"--host {args.host}: --insecure serves on loopback only; a reachable robot needs the token")
    token, where = (None, "") if args.insecure else read_token(args.token_file, create=True)
    robot = _make_robot(args.robot, args.robot_option or [])
    try:
        notes = [f"serve-robot: clients authenticate with the token in {where}"] if token is not None else []
        if not loopback:
            notes.append(
                f"serve-robot: warning: --host {args.host} is reachable from other machines; clients need the "
                "token, which authenticates them but does not encrypt the connection (use a trusted network, "
                "a VPN or an SSH tunnel)"
            )
        server = RobotServer(
            robot, args.host, args.port, token, args.realtime, args.once, args.client_timeout, notes=notes
        )
        caught = server.serve()
    finally:
        _close(robot)
    if caught:
        print(f"serve-robot: {caught} received: the robot was held and stopped", file=sys.stderr)
    return 0


def cmd_run(argv: Sequence[str]) -> int:
    from visuomotor.cli import typed
    from visuomotor.cli.flags import RUN_ALIASES, RunOptions
    from visuomotor.runtime.run import RunConfig, run_episodes

    config, opts = typed.parse(
        RunConfig,
        RunOptions,
        argv,
        prog="visuomotor run",
        description=HELP["run"],
        defaults={"policy": typed.tyro.MISSING},
        aliases=RUN_ALIASES,
    )
    if opts.robot is not None:
        return cmd_run_robot(config, opts)
    _check_writable("--json", opts.json)
    _check_writable("--video", opts.video)
    _check_not_finished("--json", opts.json, opts.overwrite)
    doc = run_episodes(config, video=opts.video, progress=not opts.quiet, json_path=opts.json)
    lo, hi = doc["success_ci95"]
    print(
        f"{config.policy} on {config.condition}: {doc['success_rate'] * 100:.1f}% success over {doc['episodes']} "
        f"episodes (95% CI {lo * 100:.1f}-{hi * 100:.1f}%)"
    )
    if "distinct_episodes" in doc:
        dlo, dhi = doc["success_ci95_distinct"]
        print(
            f"  {doc['distinct_episodes']} of them distinct (the others repeat a deterministic start): "
            f"95% CI over those {dlo * 100:.1f}-{dhi * 100:.1f}%"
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


def _loss_name(result: Mapping[str, Any]) -> str:
    """What the best loss was measured on: the validation demos, or (none held out) the training ones."""
    return "val loss" if result.get("validated", True) else "train loss (no validation split)"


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
        f"{config.model} encoder -> {result['out']}: best epoch {result['best_epoch']}, {_loss_name(result)} "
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
        f"policy ({config.effective_constraint}) -> {r['out']}: best epoch {r['best_epoch']}, {_loss_name(r)} "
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
    if args.probe_starts > 0 or args.closed_loop_episodes > 0:
        from visuomotor.runtime.collect import recorded_expert_config
        from visuomotor.runtime.probe import closed_loop_analysis, format_probe

        expert = recorded_expert_config(args.data)  # the probe's scenes come from the expert of the demos
        doc = closed_loop_analysis(args.policy, args.out, args.probe_starts, args.closed_loop_episodes, expert=expert)
        print(format_probe(doc))
    return 0


def cmd_demo(argv: Sequence[str]) -> int:
    from visuomotor.cli import typed
    from visuomotor.cli.flags import DemoFlags, DemoOptions

    flags, opts = typed.parse(DemoFlags, DemoOptions, argv, prog="visuomotor demo", description=HELP["demo"])
    if opts.pipeline == "spatial-rl":
        from visuomotor.rl.demo import RLDemoConfig, run_rl_demo, table

        if flags.preset not in ("default", "quick"):
            raise ValueError("demo --preset applies to the attractor pipeline; spatial-rl takes RLDemoConfig's")
        out = flags.out if typed.flag_value(argv, "--out") is not None else RLDemoConfig.out
        results = run_rl_demo(RLDemoConfig(out=out, quick=flags.quick, seed=flags.seed))
        print(table(results))
        print(f"report: {Path(out) / 'report.md'}")
        return 0
    from visuomotor.demo import run_demo, success_table

    config = flags.config()
    run_demo(config)
    results = json.loads((Path(config.out) / "results.json").read_text())
    print(success_table(results))
    print(f"report: {Path(config.out) / 'report.md'}")
    return 0


def rl_config(argv: Sequence[str]) -> tuple[Any, Any]:
    """``rl``'s :class:`RLConfig` (the ``--env``'s preset under the flags) and options."""
    from visuomotor.cli import typed
    from visuomotor.configs import load_preset, preset_names
    from visuomotor.rl.config import RLConfig

    def env_preset(flags: Sequence[str], from_file: Mapping[str, Any]) -> dict[str, Any]:
        env = typed.flag_value(flags, "--env") or from_file.get("env") or RLConfig.env
        preset = load_preset("rl", env) if env in preset_names("rl") else {}
        return {**preset, "env": env, "out": typed.tyro.MISSING}

    return typed.parse(
        RLConfig,
        typed.RLOptions,
        argv,
        prog="visuomotor rl",
        description=HELP["rl"],
        defaults=env_preset,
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
    "run": "closed-loop evaluation episodes (a task condition, or a robot of your own)",
    "demo": "the whole pipeline on the built-in task, with a report",
}
TYPED = {
    "collect": cmd_collect,
    "train-encoder": cmd_train_encoder,
    "train-policy": cmd_train_policy,
    "rl": cmd_rl,
    "run": cmd_run,
    "demo": cmd_demo,
}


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

    rc = sub.add_parser("record", help="teleoperated demonstrations, units marked with a key (docs/robot.md)")
    rc.add_argument("--robot", metavar="MODULE:FACTORY", required=True)
    rc.add_argument("--robot-option", metavar="KEY=VALUE", action="append")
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
    sv.add_argument("--robot-option", metavar="KEY=VALUE", action="append")
    sv.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (127.0.0.1: this machine only; 0.0.0.0: all)"
    )
    sv.add_argument("--port", type=int, default=5555)
    sv.add_argument("--realtime", action="store_true", help="carry each command out over the control period")
    sv.add_argument("--once", action="store_true", help="exit when the first client disconnects")
    sv.add_argument(
        "--token-file",
        metavar="PATH",
        help="the shared token clients must prove (default: $VISUOMOTOR_ROBOT_TOKEN, else "
        "~/.config/visuomotor/robot_token, made with a random token when missing)",
    )
    sv.add_argument("--insecure", action="store_true", help="no token (loopback only)")
    sv.add_argument(
        "--client-timeout", type=float, default=60.0, metavar="S", help="close a connection silent for S seconds"
    )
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
    an.add_argument(
        "--probe-starts",
        type=int,
        default=10,
        metavar="N",
        help="the vision probe: scenes from N expert episodes per condition (0: no probe; compound-push)",
    )
    an.add_argument(
        "--closed-loop-episodes",
        type=int,
        default=10,
        metavar="N",
        help="hidden states at rest in N closed-loop episodes against their attractors (0: none)",
    )
    an.set_defaults(func=cmd_analyze)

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
