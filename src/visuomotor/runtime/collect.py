"""Record expert demonstrations of a task into an episode file (``visuomotor collect``)."""

from __future__ import annotations

import time
from collections.abc import Generator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, get_args

from tqdm import tqdm

from visuomotor.data.episodes import MAX_SEED, Episode, EpisodeDataset, EpisodeWriter
from visuomotor.envs import CONDITIONS, expert_config, make_expert, make_task_env, task_geometry
from visuomotor.envs.geometry import check_shift
from visuomotor.envs.names import TASKS, Condition, Task
from visuomotor.runtime.rollout import rollout
from visuomotor.runtime.workers import worker_pool

PositionSet = Literal["grid", "heldout"]
POSITION_SETS: tuple[str, ...] = get_args(PositionSet)


@dataclass
class CollectConfig:
    """What ``collect`` records. Defaults: the paper-sized set (25 grid positions x 3 demos, Kase et al.
    2019, sec. IV-A) plus disturbed episodes making up ``recover_share`` of the file, so that every unit
    of the task graph, ``recover`` included, is demonstrated. ``distractor_share`` adds episodes with a
    random extra object (the distractor condition's scenes, new objects every episode) the same way."""

    #: The episode file (.h5) to write.
    out: str
    #: The task whose expert is recorded.
    task: Task = "compound-push"
    #: The evaluation condition whose scenes are recorded (docs/task.md).
    condition: Condition = "trained"
    #: Start positions: the 5 x 5 training grid or the held-out positions between its points.
    positions: PositionSet = "grid"
    #: Demonstrations recorded at each start position (each with its own seed).
    demos_per_position: int = 3
    #: Share of the file made of disturbed episodes (the block shoved mid-push), so the recovery is shown.
    recover_share: float = 0.2
    #: Share of the file made of episodes with a random extra object in the scene.
    distractor_share: float = 0.0
    #: Shove lengths (lo, hi) in metres of the recorded disturbed episodes (compound-push); None: the
    #: disturbed condition's own. Wider than the condition's, the recoveries show every relocation length.
    disturb_shift: tuple[float, float] | None = None
    #: compound-push: keep only the start positions that need at most this many strokes (None: all).
    max_pushes: int | None = None
    #: Camera image side (pixels) recorded.
    image_size: int = 64
    #: The first episode's seed: episode i of the plan uses seed + i.
    seed: int = 0
    #: Replace an existing file at ``out`` (otherwise refused).
    overwrite: bool = False
    #: compound-push's expert: the time jitter (lo, hi) of each stroke's advance; None: its default,
    #: that of every line (0.85, 1.2); (1, 1): one duration per stroke length (docs/task.md).
    push_time_jitter: tuple[float, float] | None = None
    #: compound-push's expert: its back-off after each stroke (m); None: the task's standoff, 8 mm.
    back_off: float | None = None

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"CollectConfig.task: unknown task {self.task!r}; available: {sorted(TASKS)}")
        if self.max_pushes is not None and self.task != "compound-push":
            raise ValueError("CollectConfig.max_pushes applies to compound-push only")
        if self.condition not in CONDITIONS:
            raise ValueError(f"CollectConfig.condition must be one of {list(CONDITIONS)}, got {self.condition!r}")
        if self.positions not in POSITION_SETS:
            raise ValueError(f"CollectConfig.positions must be one of {list(POSITION_SETS)}, got {self.positions!r}")
        if self.demos_per_position < 1:
            raise ValueError(f"CollectConfig.demos_per_position must be >= 1, got {self.demos_per_position}")
        if not 0.0 <= self.recover_share < 1.0:
            raise ValueError(f"CollectConfig.recover_share must lie in [0, 1), got {self.recover_share}")
        if not 0.0 <= self.distractor_share < 1.0 or self.recover_share + self.distractor_share >= 1.0:
            raise ValueError(
                "CollectConfig.distractor_share must lie in [0, 1) and leave room beside recover_share, got "
                f"{self.distractor_share} (recover_share {self.recover_share})"
            )
        if self.disturb_shift is not None:
            if self.task != "compound-push":
                raise ValueError("CollectConfig.disturb_shift applies to compound-push only")
            self.disturb_shift = check_shift(self.disturb_shift)
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(
                f"CollectConfig.seed must lie in [0, {MAX_SEED}] (episode i uses seed + i), got {self.seed}"
            )
        if self.max_pushes is not None and self.max_pushes < 1:
            raise ValueError(f"CollectConfig.max_pushes must be >= 1 or None, got {self.max_pushes}")
        if self.push_time_jitter is not None:  # a JSON list read back
            self.push_time_jitter = (float(self.push_time_jitter[0]), float(self.push_time_jitter[1]))
        self.expert_config()  # its checks too

    def expert_config(self) -> Any:
        """The expert's :class:`~visuomotor.envs.expert.ExpertConfig`, or None for its defaults."""
        return expert_config(self.task, self.push_time_jitter, self.back_off, "CollectConfig")

    def plan(self) -> list[dict[str, Any]]:
        """Every episode to record: ``{"seed", "options"}``; episode i uses seed ``seed + i``."""
        task = task_geometry(self.task)
        base = task.heldout_positions() if self.positions == "heldout" else task.grid_positions()
        if self.max_pushes is not None:
            base = [p for p in base if task.pushes_needed(p[1]) <= self.max_pushes]
        if not base:
            raise ValueError(f"no start position needs at most {self.max_pushes} pushes")
        plan = [(self.condition, p) for p in base for _ in range(self.demos_per_position)]
        rest = 1.0 - self.recover_share - self.distractor_share
        n_disturbed = round(len(plan) * self.recover_share / rest)
        n_distractor = round(len(plan) * self.distractor_share / rest)
        plan += [("disturbed", base[i % len(base)]) for i in range(n_disturbed)]
        plan += [("distractor", base[i % len(base)]) for i in range(n_distractor)]
        shift = {} if self.disturb_shift is None else {"disturb_shift": list(self.disturb_shift)}
        return [
            {
                "seed": self.seed + i,
                "options": {
                    "condition": c,
                    "position": [float(p[0]), float(p[1])],
                    **(shift if c == "disturbed" else {}),
                },
            }
            for i, (c, p) in enumerate(plan)
        ]


def recorded_expert_config(path: str | Path) -> Any:
    """The expert's config that ``collect`` recorded the episode file ``path`` with (its
    ``collect_config`` attribute), or None for the expert's defaults (also for files of another source)."""
    with EpisodeDataset(path) as ds:
        doc = ds.collect_config or {}
    where = f"{path}'s collect_config"
    return expert_config(doc.get("task", "compound-push"), doc.get("push_time_jitter"), doc.get("back_off"), where)


#: Planned episodes per job of a worker process (``collect(workers > 1)``): each job makes its own
#: environment and renderer, records its episodes and closes it.
CHUNK = 8


def _expert_chunk(
    task: str, image_size: int, items: list[dict[str, Any]], settings: Any = None
) -> list[Episode | None]:
    """Record planned episodes with the scripted expert (its config ``settings``) in a fresh environment
    (a worker's job): each successful episode, or ``None`` for a failed one, in plan order."""
    env = make_task_env(task, image_size=image_size)
    try:
        expert = make_expert(task, env.unwrapped, settings)
        results = (rollout(env, expert, item["seed"], item["options"], record=True) for item in items)
        return [r.episode if r.success else None for r in results]
    finally:
        env.close()


def _expert_episodes(config: CollectConfig, plan: list[dict[str, Any]], workers: int) -> Generator[Episode | None]:
    """The expert's episodes of ``plan`` in plan order, recorded by ``workers`` processes (spawned, one
    renderer each) :data:`CHUNK` episodes at a time. Every episode is seeded by its plan entry alone
    (``env.reset(seed)``, the expert's ``reset(seed)``), so the file is the same as one process writes
    (tested)."""
    chunks = [plan[i : i + CHUNK] for i in range(0, len(plan), CHUNK)]
    pool = worker_pool(workers)
    try:
        settings = config.expert_config()
        jobs = [pool.submit(_expert_chunk, config.task, config.image_size, c, settings) for c in chunks]
        for job in jobs:
            yield from job.result()
    finally:  # stopped early (an error, an interrupt): the jobs not yet started are dropped
        pool.shutdown(cancel_futures=True)


def collect(config: CollectConfig, progress: bool = True, workers: int = 1) -> dict[str, Any]:
    """Record the planned episodes with the scripted expert; keep the successful ones.

    Returns ``{"out", "demos", "failed", "steps", "seconds"}``. Each finished demo is on disk as soon
    as it is done (see :class:`~visuomotor.data.episodes.EpisodeWriter`); with ``workers > 1`` the
    episodes are recorded in that many processes and written in plan order as they arrive: the same
    file.
    """
    if workers < 1:
        raise ValueError(f"collect: workers must be >= 1, got {workers}")
    plan = config.plan()
    env = make_task_env(config.task, image_size=config.image_size)
    base = env.unwrapped
    expert = make_expert(config.task, base, config.expert_config())
    parallel = workers > 1
    if parallel:  # the workers render; this process only writes
        env.close()
    start = time.perf_counter()
    failed: list[int] = []
    writer = EpisodeWriter(
        config.out,
        env_id=env.spec.id,
        env_kwargs={"image_size": config.image_size},
        fps=base.task.control_hz,
        task_graph=base.task_graph,
        overwrite=config.overwrite,
        attrs={"collect_config": asdict(config)},
    )
    recorded = _expert_episodes(config, plan, workers) if parallel else None
    try:
        bar = tqdm(total=len(plan), desc="collect", unit="demo", disable=not progress)
        for item in plan:
            if recorded is not None:
                episode = next(recorded)
            else:
                result = rollout(env, expert, item["seed"], item["options"], record=True)
                episode = result.episode if result.success else None
            if episode is not None:
                writer.append(episode)
            else:
                failed.append(item["seed"])
            bar.update()
            bar.set_postfix(demos=writer.count, failed=len(failed))
        bar.close()
    except BaseException:
        writer.abort()  # an interrupted --overwrite keeps the old file
        raise
    finally:
        if recorded is not None:
            recorded.close()
        writer.close()
        env.close()
    return {
        "out": str(Path(config.out)),
        "demos": writer.count,
        "failed": failed,
        "steps": writer.total,
        "seconds": time.perf_counter() - start,
    }
