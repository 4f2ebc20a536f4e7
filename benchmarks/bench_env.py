"""Environment speed: control steps/s with a fresh camera frame every step, and dataset collection time.

Run: ``.venv/bin/python benchmarks/bench_env.py`` (or ``make bench``). Prints a table and writes
``benchmarks/results/env.json``. Baselines measured in the same run: the bare MuJoCo physics of one
control step (50 substeps, no rendering) and a bare ``mujoco.Renderer`` frame of the same scene, so the
environment's own overhead is visible as a ratio. Targets on the 2-core reference machine: >= 400
steps/s at 64x64 and the default dataset in under 2 minutes. ``fetch-pick-place`` and ``fetch-push``
(Gymnasium-Robotics' FetchPickAndPlace and FetchPush under the project's wrapper) the same way: the
control step (20 substeps) against its bare physics and a bare frame of its camera.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from visuomotor.envs import CompoundPushEnv
from visuomotor.envs.expert import ScriptedExpert
from visuomotor.envs.rendering import make_renderer
from visuomotor.runtime.collect import CollectConfig, collect

RESULTS = Path(__file__).parent / "results"


FETCH_TASKS = ("fetch-pick-place", "fetch-push")


def _median_rate(fn, n: int, repeats: int = 3) -> float:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def bench_steps(image_size: int, n: int) -> dict[str, float]:
    import mujoco  # after visuomotor, which chose the OpenGL backend (MUJOCO_GL)

    env = CompoundPushEnv(image_size=image_size)
    obs, _ = env.reset(seed=0, options={"condition": "trained", "position": (0.02, -0.02)})
    expert = ScriptedExpert(env, seed=0)

    def env_steps(k: int) -> None:
        nonlocal obs, expert
        for _ in range(k):
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                obs, _ = env.reset(seed=0, options={"condition": "trained", "position": (0.02, -0.02)})
                expert = ScriptedExpert(env, seed=0)

    def physics_only(k: int) -> None:
        for _ in range(k):
            for _ in range(env.task.substeps):
                mujoco.mj_step(env.model, env.data)

    renderer = None

    def render_only(k: int) -> None:
        for _ in range(k):
            renderer.update_scene(env.data, camera="top")
            renderer.render()

    env_rate = _median_rate(env_steps, n)
    physics_rate = _median_rate(physics_only, n)
    env.close()  # one renderer per process at a time
    renderer = make_renderer(env.model, image_size, image_size)
    render_rate = _median_rate(render_only, n)
    renderer.close()
    return _row(image_size, env_rate, physics_rate, render_rate)


def _row(image_size: int, env_rate: float, physics_rate: float, render_rate: float) -> dict[str, float]:
    """One table row: the env's rate against its bare physics and frame run one after the other."""
    bare = 1.0 / (1.0 / physics_rate + 1.0 / render_rate)
    return {
        "image_size": image_size,
        "env_steps_per_s": env_rate,
        "bare_physics_steps_per_s": physics_rate,
        "bare_render_frames_per_s": render_rate,
        "bare_physics_plus_render_per_s": bare,
        "env_over_bare": env_rate / bare,
    }


def bench_fetch(task: str, image_size: int, n: int) -> dict[str, float]:
    import mujoco

    from visuomotor.envs import make_expert
    from visuomotor.envs.fetch import CAMERA, FETCH_ENVS

    env = FETCH_ENVS[task](image_size=image_size)
    obs, _ = env.reset(seed=0, options={"condition": "trained"})
    expert = make_expert(task, env)
    model, data = env.fetch.model, env.fetch.data

    def env_steps(k: int) -> None:
        nonlocal obs
        for _ in range(k):
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                obs, _ = env.reset(seed=0, options={"condition": "trained"})
                expert.reset(0)

    def physics_only(k: int) -> None:
        for _ in range(k):
            mujoco.mj_step(model, data, nstep=env.fetch.n_substeps)

    env_rate = _median_rate(env_steps, n)
    physics_rate = _median_rate(physics_only, n)
    snapshot = env.get_state()
    env.close()  # one renderer per process at a time
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.distance, camera.azimuth, camera.elevation = CAMERA["distance"], CAMERA["azimuth"], CAMERA["elevation"]
    camera.lookat[:] = CAMERA["lookat"]
    mujoco.mj_setState(model, data, snapshot, mujoco.mjtState.mjSTATE_INTEGRATION)
    renderer = make_renderer(model, image_size, image_size)

    def render_only(k: int) -> None:
        for _ in range(k):
            renderer.update_scene(data, camera=camera)
            renderer.render()

    render_rate = _median_rate(render_only, n)
    renderer.close()
    return _row(image_size, env_rate, physics_rate, render_rate)


def bench_collect() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "default.h5"
        t0 = time.perf_counter()
        result = collect(CollectConfig(out=str(out)), progress=False)
        seconds = time.perf_counter() - t0
        size = out.stat().st_size
    return {"demos": result["demos"], "steps": result["steps"], "seconds": seconds, "file_mb": size / 1e6}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--no-collect", action="store_true")
    args = p.parse_args()
    rows = [bench_steps(s, args.steps) for s in (64, 128)]
    fetch = {task: [bench_fetch(task, s, args.steps // 3) for s in (64, 128)] for task in FETCH_TASKS}
    head = ("task", "image", "env steps/s", "bare physics steps/s", "bare render frames/s", "bare physics+render /s")
    print("| " + " | ".join(head) + " | env / bare |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for task, r in [*(("compound-push", r) for r in rows), *((t, r) for t in FETCH_TASKS for r in fetch[t])]:
        print(
            f"| {task} | {r['image_size']}x{r['image_size']} | {r['env_steps_per_s']:.0f} "
            f"| {r['bare_physics_steps_per_s']:.0f} | {r['bare_render_frames_per_s']:.0f} "
            f"| {r['bare_physics_plus_render_per_s']:.0f} | {r['env_over_bare']:.2f} |"
        )
    doc: dict = {"machine": platform.processor() or platform.machine(), "steps": rows}
    doc.update({task.replace("-", "_"): fetch[task] for task in FETCH_TASKS})
    if not args.no_collect:
        c = bench_collect()
        doc["collect_default"] = c
        print(
            f"\ncollect (default dataset): {c['demos']} demos, {c['steps']} steps in {c['seconds']:.1f} s, "
            f"{c['file_mb']:.1f} MB"
        )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "env.json").write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
