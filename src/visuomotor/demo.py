"""``visuomotor demo``: the main job on the built-in task, with a report.

collect the default dataset -> train the spatial encoder -> train the multiple-attractor LSTM (the
full demo: the best of 3 by validation episodes, :mod:`visuomotor.runtime.select`) -> evaluate it closed
loop on every condition -> analyse its hidden states -> ``OUT/report.md``. ``OUT`` holds ``data.h5``,
``encoder/``, ``policy/`` (and ``policy.candidates/``), ``results.json`` and the figures.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from visuomotor.configs import check_fields, load_preset
from visuomotor.data.inspect import format_summary, summarize
from visuomotor.encoders.train import EncoderTrainConfig, train_encoder
from visuomotor.envs import CONDITIONS, make_task_env
from visuomotor.envs.names import Condition, Task
from visuomotor.evaluation.analyze import analyze
from visuomotor.policies.train import PolicyTrainConfig
from visuomotor.runtime.collect import CollectConfig, collect
from visuomotor.runtime.run import RunConfig, load_policy, run_episodes
from visuomotor.runtime.select import PolicySelectConfig, train_and_select
from visuomotor.runtime.trajectory import trajectory_rmse
from visuomotor.runtime.workers import worker_pool
from visuomotor.training.checkpoint import atomic_write_json, atomic_write_text
from visuomotor.training.loop import one_torch_thread

#: The sections of an attractor preset and the typed config each one fills.
SECTIONS = ("collect", "encoder", "policy", "select", "evaluate")
#: The fields of each section that the demo sets itself: the stages' files (in ``out``), the seed (the
#: demo's ``seed``), ``overwrite`` (each stage writes afresh into the demo's folder), the evaluated
#: policy and condition. A run folder's ``config.json`` holds them; read back, the demo's own replace
#: them. (The evaluation's ``max_pushes`` is the collection's too: checked, see ``_drop_derived``.)
DERIVED = {
    "collect": ("out", "seed", "overwrite"),
    "encoder": ("data", "out", "seed", "overwrite"),
    "policy": ("data", "encoder", "out", "seed", "overwrite"),
    "select": (),
    "evaluate": ("policy", "condition", "seed"),
}


@dataclass
class DemoConfig:
    """``visuomotor demo``: a preset (``configs/attractor/<name>.json`` or a JSON file) gives, per stage,
    the settings in which the demo differs from that stage's command (``collect``, ``train-encoder``,
    ``train-policy``, ``run``; ``select``: how many policy candidates, and their validation,
    :class:`~visuomotor.runtime.select.PolicySelectConfig`); the sections passed here override the
    preset's. ``default`` is the full demo; ``quick`` (``--quick``) records 5 demos at each start position
    one stroke from the goal, trains briefly and runs 5 episodes per condition (what CI runs). Another
    ``task`` has its own two presets, ``<task>`` and ``<task>-quick``. ``OUT/config.json`` holds every
    resolved config."""

    #: The run folder (data.h5, encoder/, policy/, results.json, report.md).
    out: str = "runs/demo"
    #: A small but real run (what CI runs): the ``quick`` preset.
    quick: bool = False
    #: A preset of the package (``default``, ``quick``) or a .json file of one.
    preset: str = "default"
    #: The seed of every stage (collection, both trainings, the evaluation episodes).
    seed: int = 0
    #: The task the demo records, trains and evaluates on (its presets: ``<task>``, ``<task>-quick``).
    task: Task = "compound-push"
    #: Worker processes of the collection (the same file as one process writes) and of the evaluation
    #: (one PyTorch thread each; the conditions are shared among them).
    workers: int = 2
    #: Replace a finished run (``OUT/results.json``) in ``out``; otherwise it is refused, so nothing is lost.
    overwrite: bool = False
    collect: dict[str, Any] = field(default_factory=dict)
    encoder: dict[str, Any] = field(default_factory=dict)
    policy: dict[str, Any] = field(default_factory=dict)
    select: dict[str, Any] = field(default_factory=dict)
    evaluate: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"DemoConfig.workers must be >= 1, got {self.workers}")
        if self.quick:
            if self.preset not in ("default", "quick"):
                raise ValueError(f"DemoConfig: quick is the 'quick' preset; got preset {self.preset!r} as well")
            self.preset = "quick"
        if self.task != "compound-push" and self.preset in ("default", "quick"):
            self.preset = self.task if self.preset == "default" else f"{self.task}-quick"
        doc = load_preset("attractor", self.preset)
        unknown = set(doc) - set(SECTIONS)
        if unknown:
            raise ValueError(f"attractor preset {self.preset!r}: unknown sections {sorted(unknown)}; use {SECTIONS}")
        classes = (CollectConfig, EncoderTrainConfig, PolicyTrainConfig, PolicySelectConfig, RunConfig)
        for name, cls in zip(SECTIONS, classes, strict=True):
            where = f"attractor preset {self.preset!r}, section {name!r}"
            section = check_fields(cls, doc.get(name, {}), where)
            setattr(self, name, {**section, **check_fields(cls, getattr(self, name), f"DemoConfig.{name}")})
        self._drop_derived()
        for name in ("collect", "evaluate"):  # the demo's task is every stage's
            section = getattr(self, name)
            if section.setdefault("task", self.task) != self.task:
                raise ValueError(f"DemoConfig: task {self.task!r}, but section {name!r} says {section['task']!r}")
        # Validated now, with the typed configs' own checks, rather than minutes into the run.
        try:
            self.collect_config("x")
            self.encoder_config("x", "x")
            self.policy_config("x", "x", "x")
            select = self.select_config()
            self.run_config("x", CONDITIONS[0])
        except TypeError as exc:  # e.g. a field the demo sets itself (seed, out, data)
            raise ValueError(f"attractor preset {self.preset!r}: {exc}") from exc
        if select.candidates > 1 and self.task != "compound-push":
            raise ValueError(f"DemoConfig: policy candidates are chosen on compound-push's starts, not {self.task!r}'s")

    def _drop_derived(self) -> None:
        """Remove from each section the fields the demo sets itself (:data:`DERIVED`): a run folder's
        ``config.json`` read back with another ``out`` or ``seed`` replays the run there, with that seed
        in every stage. An evaluation ``max_pushes`` other than the collection's is refused."""
        for name, fields in DERIVED.items():
            for key in fields:
                getattr(self, name).pop(key, None)
        pushes = self.evaluate.pop("max_pushes", self.collect.get("max_pushes"))
        if pushes != self.collect.get("max_pushes"):
            raise ValueError(
                f"DemoConfig: section 'evaluate' sets max_pushes {pushes}, the collection's is "
                f"{self.collect.get('max_pushes')}: the demo evaluates on the starts it recorded"
            )

    @property
    def episodes(self) -> int:
        return self.run_config("x", CONDITIONS[0]).episodes

    @property
    def max_pushes(self) -> int | None:
        return self.collect_config("x").max_pushes

    def collect_config(self, out: str, recover_share: float | None = None) -> CollectConfig:
        share = {} if recover_share is None else {"recover_share": recover_share}
        return CollectConfig(out=out, seed=self.seed, overwrite=True, **{**self.collect, **share})

    def encoder_config(self, data: str, out: str) -> EncoderTrainConfig:
        # A demo run retrains from scratch into its own folder.
        kw = {"overwrite": True, **self.encoder}
        return EncoderTrainConfig(data=data, out=out, seed=self.seed, **kw)

    def policy_config(self, data: str, encoder: str, out: str) -> PolicyTrainConfig:
        kw = {"overwrite": True, **self.policy}
        return PolicyTrainConfig(data=data, encoder=encoder, out=out, seed=self.seed, **kw)

    def select_config(self) -> PolicySelectConfig:
        return PolicySelectConfig(**self.select)

    def run_config(self, policy: str, condition: Condition) -> RunConfig:
        # The evaluation's starts are the recorded ones, and the expert it compares with
        # (--expert-reference) is the one the demos came from.
        collect = self.collect_config("x")
        expert = {"push_time_jitter": collect.push_time_jitter, "back_off": collect.back_off}
        return RunConfig(
            policy=policy,
            condition=condition,
            seed=self.seed,
            max_pushes=collect.max_pushes,
            **{**expert, **self.evaluate},
        )

    def resolved(self, out: Path) -> dict[str, Any]:
        """Every config the run uses, in full (``OUT/config.json``)."""
        data, enc, pol = str(out / "data.h5"), str(out / "encoder"), str(out / "policy")
        return {
            **{k: getattr(self, k) for k in ("out", "preset", "seed", "task", "workers")},
            # Read back with --config, the file replays the run; it replaces a finished one only when asked.
            "overwrite": False,
            "collect": asdict(self.collect_config(data)),
            "encoder": asdict(self.encoder_config(data, enc)),
            "policy": asdict(self.policy_config(data, enc, pol)),
            "select": asdict(self.select_config()),
            "evaluate": {k: v for k, v in asdict(self.run_config(pol, CONDITIONS[0])).items() if k != "condition"},
        }


#: What ``results.json`` keeps of each condition's ``run --json`` document (the distinct ones where
#: episodes repeat a deterministic start).
RESULT_KEYS = (
    "success_rate",
    "success_ci95",
    "episodes",
    "distinct_episodes",
    "success_ci95_distinct",
    "state_machine",
)


def run_demo(config: DemoConfig, progress: bool = True) -> str:
    """Run the pipeline into ``config.out``; return the report (also written as ``report.md``)."""
    out = Path(config.out)
    if (out / "results.json").is_file() and not config.overwrite:
        raise FileExistsError(f"{out} holds a finished demo run; pass --overwrite to replace it, or another --out")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "config.json", config.resolved(out))
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    data = out / "data.h5"
    collected = collect(config.collect_config(str(data)), progress=progress, workers=config.workers)
    times["collect"] = time.perf_counter() - t0
    summary = summarize(data)

    t = time.perf_counter()
    enc_dir = out / "encoder"
    train_encoder(config.encoder_config(str(data), str(enc_dir)), progress=progress)
    times["encoder"] = time.perf_counter() - t

    t = time.perf_counter()
    pol_dir = out / "policy"
    policy = config.policy_config(str(data), str(enc_dir), str(pol_dir))
    image_size = config.run_config(str(pol_dir), CONDITIONS[0]).image_size
    selection = train_and_select(policy, config.select_config(), config.task, image_size, config.workers, progress)
    times["policy"] = time.perf_counter() - t

    t = time.perf_counter()
    results: dict[str, Any] = {"conditions": {}}
    for condition, doc in evaluate_conditions(config, str(pol_dir), progress=progress).items():
        results["conditions"][condition] = {k: doc[k] for k in RESULT_KEYS if k in doc}
        results["conditions"][condition]["control_latency_ms"] = doc.get("control_latency_ms")
    times["evaluate"] = time.perf_counter() - t
    results["trajectory"] = trajectory_check(str(pol_dir), config)
    analysis = analyze(str(pol_dir), str(data), str(out / "analysis"))
    times["total"] = time.perf_counter() - t0
    results["seconds"] = times
    if selection is not None:
        results["policy_candidates"] = selection
    atomic_write_json(out / "results.json", results)
    report = _report(config, collected, summary, results, analysis, times)
    atomic_write_text(out / "report.md", report)
    return report


def _evaluate_condition(config: DemoConfig, pol_dir: str, condition: Condition, progress: bool) -> dict[str, Any]:
    """One condition's episodes on one PyTorch thread (a worker process's job); writes ``run_C.json``."""
    torch.set_num_threads(1)
    doc = run_episodes(
        config.run_config(pol_dir, condition), video=str(Path(config.out) / f"run_{condition}.mp4"), progress=progress
    )
    atomic_write_json(Path(config.out) / f"run_{condition}.json", doc)
    return doc


def evaluate_conditions(
    config: DemoConfig, pol_dir: str, progress: bool = True, conditions: tuple[Condition, ...] = CONDITIONS
) -> dict[str, dict[str, Any]]:
    """Run each condition's episodes, ``config.workers`` conditions at a time in fresh processes (each
    with its own renderer and one PyTorch thread, so the outcome does not depend on the number of
    workers); ``run --json`` documents by condition, in ``conditions``' order."""
    if config.workers <= 1:
        with one_torch_thread():
            return {c: _evaluate_condition(config, pol_dir, c, progress) for c in conditions}
    with worker_pool(config.workers) as pool:
        futures = {c: pool.submit(_evaluate_condition, config, pol_dir, c, False) for c in conditions}
        docs: dict[str, dict[str, Any]] = {}
        for c in conditions:
            docs[c] = futures[c].result()
            if progress:
                print(f"run {c}: {docs[c]['success_rate']:.0%} of {docs[c]['episodes']} episodes", flush=True)
    return docs


def trajectory_check(pol_dir: str, config: DemoConfig, episodes: int = 3) -> dict[str, Any]:
    """Closed-loop joint RMSE against the expert on the first evaluation episodes' trained positions (at
    most as many as each condition runs), relative to holding the start posture
    (:mod:`visuomotor.runtime.trajectory`)."""
    run = config.run_config(pol_dir, "trained")
    env = make_task_env(run.task)
    try:
        policy = load_policy(pol_dir, env, run.task)
        expert = run.expert_config()
        starts = [run.episode_options(i)["position"] for i in range(min(episodes, run.episodes))]
        rows = [
            trajectory_rmse(env, policy, config.seed + i, start, task=run.task, expert=expert)
            for i, start in enumerate(starts)
        ]
    finally:
        env.close()
    return {
        "episodes": rows,
        "median_ratio": float(np.median([r["ratio"] for r in rows])),
        "median_dtw_ratio": float(np.median([r["dtw_ratio"] for r in rows])),
    }


def success_table(results: dict[str, Any]) -> str:
    rows = [
        "| condition | success | 95% Wilson interval | episodes | distinct episodes (interval over them) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for c, v in results["conditions"].items():
        lo, hi = v["success_ci95"]
        distinct = "all"
        if "distinct_episodes" in v:
            dlo, dhi = v["success_ci95_distinct"]
            distinct = f"{v['distinct_episodes']} ({dlo * 100:.1f}-{dhi * 100:.1f}%)"
        rows.append(
            f"| {c} | {v['success_rate'] * 100:.1f}% | {lo * 100:.1f}-{hi * 100:.1f}% | {v['episodes']} | {distinct} |"
        )
    return "\n".join(rows)


def state_machine_table(results: dict[str, Any]) -> str:
    """Per condition: strokes per episode (the expert's from the same starts beside, where measured), the
    share of consecutive strokes with READY decoded between them and of steps decoded undefined."""
    rows = [
        "| condition | strokes per episode | strokes: episodes with 0 / 1 / 2 / 3+ | READY decoded between strokes "
        "| steps decoded undefined |",
        "| --- | --- | --- | --- | --- |",
    ]
    for c, v in results["conditions"].items():
        m = v.get("state_machine")
        if not m or "strokes_per_episode" not in m:
            continue
        hist = m["strokes_histogram"]
        spread = [hist.get(str(k), 0) for k in range(3)] + [sum(n for k, n in hist.items() if int(k) >= 3)]
        share = m.get("ready_between_strokes_share")
        between = "-" if share is None else f"{share * 100:.0f}%"
        undefined = f"{m['undefined_share'] * 100:.0f}%" if "undefined_share" in m else "-"
        rows.append(
            f"| {c} | {m['strokes_per_episode']:.2f} | {' / '.join(map(str, spread))} | {between} | {undefined} |"
        )
    return "\n".join(rows) if len(rows) > 2 else ""


def _selection_line(doc: dict[str, Any]) -> str:
    scores = ", ".join(f"{c['successes']}" for c in doc["candidates"])
    return (
        f"The policy is candidate {doc['chosen']} of {len(doc['candidates'])} (validation successes per candidate: "
        f"{scores}; `policy.candidates/candidates.json`)."
    )


def _report(config: DemoConfig, collected: dict, summary: dict, results: dict, analysis: dict, times: dict) -> str:
    d = analysis["distances"]
    lat = next((v["control_latency_ms"] for v in results["conditions"].values() if v.get("control_latency_ms")), None)
    lines = [
        "# visuomotor demo report",
        "",
        f"Configuration: preset `{config.preset}`, seed {config.seed} (every resolved setting: `config.json`).",
        "",
        "## Closed-loop success of the multiple-attractor LSTM",
        "",
        success_table(results),
        "",
        *([_selection_line(results["policy_candidates"]), ""] if "policy_candidates" in results else []),
        *(
            [
                "The state machine in closed loop (strokes: the paddle's advances toward the goal, each after "
                "backing off, counted from the simulator; the expert makes 2.2 per trained episode):",
                "",
                state_machine_table(results),
                "",
            ]
            if state_machine_table(results)
            else []
        ),
        (f"Control step (encode + LSTM step): median {lat['median']:.2f} ms, p95 {lat['p95']:.2f} ms." if lat else ""),
        "",
        "Closed-loop joint trajectory against the expert's from the same start (RMSE step by step over the "
        "expert's episode, and after time alignment by dynamic time warping; `hold` = standing still at the "
        "start posture; ratio = policy / hold):",
        "",
        "| seed | position (cm) | policy RMSE (rad) | hold RMSE (rad) | ratio | time-aligned ratio |",
        "| --- | --- | --- | --- | --- | --- |",
        *(
            f"| {r['seed']} | ({r['position'][0] * 100:.0f}, {r['position'][1] * 100:.0f}) | "
            f"{r['policy_rmse_rad']:.3f} | {r['hold_rmse_rad']:.3f} | {r['ratio']:.2f} | {r['dtw_ratio']:.2f} |"
            for r in results["trajectory"]["episodes"]
        ),
        "",
        "## Attractors",
        "",
        f"Mean `||H_p(T) - H_q(0)||` over pairs in E: {d['in_E']:.3f}; over pairs not in E: {d['not_in_E']:.3f} "
        f"(ratio {d['ratio']:.2f}).",
        "",
        "![hidden-state PCA](analysis/pca_2d.png)",
        "",
        "Loss curves: ![policy loss](policy/loss_curves.png) ![encoder loss](encoder/loss_curves.png)",
        "",
        "Videos: " + ", ".join(f"`run_{c}.mp4`" for c in CONDITIONS) + " (first episode of each condition, with the "
        "unit, the decoded attractor and the arm's actual state written on each frame).",
        "",
        "## Data",
        "",
        f"{collected['demos']} demos, {collected['steps']} steps.",
        "",
        "```",
        format_summary(summary),
        "```",
        "",
        "Time (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()),
        "",
    ]
    return "\n".join(lines)
