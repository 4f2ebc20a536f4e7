"""The spatial-autoencoder RL pipeline (Finn et al. 2016, sec. V; docs/methods.md B2 steps 1-4).

``OUT/oracle/`` (1) controllers without vision (object position given) -> ``OUT/images.h5`` (2) their
rollouts with camera images, stored as episodes -> ``OUT/encoder/`` (3) the encoder trained on them with
``train-encoder``'s code, unchanged -> ``OUT/vision/`` (4) controllers with the feature points in their
state and cost, started from the stage-1 controllers. A stage whose output exists is not rerun, so a stage
can be redone alone by deleting its output. Trials per condition count every rollout of every stage
(image collection included).
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from visuomotor.rl.controller import LinearGaussianController
from visuomotor.rl.gps import load_policy, train_gps_stage
from visuomotor.rl.learner import one_thread
from visuomotor.rl.run import (
    RLConfig,
    load_controllers,
    load_samples,
    rollout,
    train_stage,
)
from visuomotor.rl.state import StateBuilder
from visuomotor.rl.tasks import GymTask, make_task
from visuomotor.training.checkpoint import atomic_write_json

JSON_KEYS = ("final_distance_cm", "trials_per_condition", "cost_per_iteration")

#: Feature points kept for the learner need only this presence (the encoder issue's default is 0.5):
#: in Pusher's 64x64 view the object and the arm are a few pixels, their softmax maps spread, and at 0.5
#: no point that follows them was kept (one static point instead). Moving and smooth are still required.
RL_MIN_PRESENCE = 0.1
#: Feature points of the pipeline's spatial encoder: with 16 no point followed Pusher's object, with 32
#: one did (docs/experiments/rl-history.md).
RL_POINTS = 32


def stage2_columns(task: GymTask) -> dict[str, slice]:
    """The columns of a stage-2 episode's ``states``: object xy, tip, joint velocities (what a vision
    state needs besides the image and the joints)."""
    d, n = task.spec.tip_dims, task.spec.arm_joints
    return {"object": slice(0, 2), "tip": slice(2, 2 + d), "joint_velocities": slice(2 + d, 2 + d + n)}


def _stage(config: RLConfig, task: GymTask, builder: StateBuilder, name: str, **kw: Any) -> tuple[dict, list]:
    out = Path(config.out) / name
    if (out / "results.json").is_file() and has_controllers(out):
        return json.loads((out / "results.json").read_text()), load_controllers(out / "controllers")
    doc = train_stage(replace(config, out=str(out), state=builder.kind), task, builder, **kw)
    return doc, load_controllers(out / "controllers")


def has_controllers(out: Path) -> bool:
    """Whether stage folder ``out`` holds its controllers (as a checkpoint folder, or the earlier file)."""
    return (out / "controllers" / "config.json").is_file() or (out / "controllers.safetensors").is_file()


def gps_stage(
    config: RLConfig,
    task: GymTask,
    builder: StateBuilder,
    before: dict[str, Any],
    before_dir: str | Path,
    controllers: list[LinearGaussianController],
    **kw: Any,
) -> tuple[dict[str, Any], list[Any]]:
    """The optional last stage (docs/methods.md B2 step 5): guided policy search in ``OUT/gps/`` for
    ``config.gps_iterations``, started from the previous stage's controllers (``before`` its results,
    ``before_dir`` its folder; with ``config.gps_samples="previous"`` its last rollouts seed GPS's priors
    and first S-step).
    Returns the run's results — the policy's, with trials per condition
    counting both stages and ``stages`` holding each stage's figures — and the policy once per condition.
    ``config.gps_step`` says whether the stage starts from a KL step multiplier of 1 or the previous
    stage's last."""
    out = Path(config.out) / "gps"
    has_policy = (out / "policy" / "config.json").is_file() or (out / "policy.json").is_file()
    if not ((out / "results.json").is_file() and has_policy):
        stage = replace(config, out=str(out), state=builder.kind, iterations=config.gps_iterations)
        mults = [h[-1]["step_mult"] for h in before["history"]] if config.gps_step == "inherit" else None
        samples = Path(before_dir) / "samples.safetensors"
        prior = load_samples(samples) if config.gps_samples == "previous" and samples.is_file() else None
        train_gps_stage(stage, task, builder, controllers=controllers, step_mults=mults, prior_data=prior, **kw)
    gps_doc = json.loads((out / "results.json").read_text())
    doc = dict(gps_doc)
    doc["trials_per_condition"] = before["trials_per_condition"] + gps_doc["trials_per_condition"]
    keys = (*JSON_KEYS, "unseen")
    stages = before["stages"] if "stages" in before else {"controllers": {k: before[k] for k in keys if k in before}}
    doc["stages"] = {**stages, "gps": {k: gps_doc[k] for k in keys}}
    policy = load_policy(out / "policy")
    return doc, [policy] * len(gps_doc["per_condition_cm"])


def collect_images(
    config: RLConfig,
    task: GymTask,
    builder: StateBuilder,
    controllers: list[LinearGaussianController],
    path: Path,
    per_condition: int,
) -> None:
    """Stage 2: rollouts of ``controllers`` (with their exploration noise) with camera images, as episodes."""
    from visuomotor.data.episodes import Episode, EpisodeWriter

    if path.is_file():
        return
    rng = np.random.default_rng([config.seed, 3])
    tmp = path.with_name(path.name + ".partial")
    writer = EpisodeWriter(
        tmp, config.env, {"render_mode": "rgb_array", "width": 64, "height": 64}, 1 / task.dt, overwrite=True
    )
    n = task.spec.arm_joints
    for c, ctrl in enumerate(controllers):
        for _ in range(per_condition):
            r = rollout(task, builder, ctrl, c, rng, config.perturbation, images=True)
            assert r.images is not None
            # the columns of stage2_columns, in its order
            states = np.concatenate([r.object_xy, r.tip, r.X[:, builder.layout["joint_velocities"]]], axis=1)
            writer.append(
                Episode(
                    images=r.images,
                    joints=r.X[:, :n].astype(np.float32),
                    actions=r.U.astype(np.float32),
                    states=states,
                    seed=0,
                    reset_options={"condition": c, "offset": r.offset.tolist()},
                )
            )
    writer.close()
    tmp.replace(path)


def goal_features(task: GymTask, builder: StateBuilder, condition: int) -> np.ndarray:
    """Feature-point targets: the encoder's features of an image of the goal configuration (object at
    the goal, the tip where a push ends; Reacher: the tip on the target)."""
    task.pose_goal(condition)
    return builder.features(task.render())


def vision_init(
    oracle: LinearGaussianController,
    oracle_layout: dict[str, slice],
    vision: StateBuilder,
    object_mean: np.ndarray,
) -> LinearGaussianController:
    """Start stage 4 from the stage-1 controller: the same gains on joints and tip, and its object
    feedback folded into the bias at the object's mean trajectory ``object_mean [T, 2]`` (no gain on
    the feature points)."""
    T, du, _ = oracle.K.shape
    K = np.zeros((T, du, vision.dim))
    for name in ("joints", "joint_velocities", "tip", "tip_velocity"):
        K[:, :, vision.layout[name]] = oracle.K[:, :, oracle_layout[name]]
    k_obj = oracle.K[:, :, oracle_layout["object"]]
    k = oracle.k + np.einsum("tuk,tk->tu", k_obj, object_mean)
    return LinearGaussianController(K, k, oracle.cov)


def _stage2_frames(images: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame ``[N, H, W, 3]`` of the stage-2 rollouts and the state recorded with it ``[N, 4]``
    (object xy, tip xy)."""
    from visuomotor.data.episodes import EpisodeDataset

    frames, states = [], []
    with EpisodeDataset(images) as ds:
        for i in range(len(ds)):
            ep = ds.load(i)
            frames.append(ep.images)
            states.append(ep.states[:, :4])
    return np.concatenate(frames), np.concatenate(states)


def stage2_trajectories(
    builder: StateBuilder, images: str | Path, conditions: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The stage-2 rollouts as ``builder``'s states, per condition: ``(X [N, T, dx], U [N, T, du])``,
    each step's state built from the recorded joints, joint velocities, tip and camera image exactly as
    a live step is (:meth:`StateBuilder.recorded`). They seed stage 4's dynamics prior
    (``RLConfig.vision_prior = "images"``): trajectories of the controllers stage 4 starts from, which
    cost no extra trial."""
    from visuomotor.data.episodes import EpisodeDataset

    cols = stage2_columns(builder.task)
    per: list[tuple[list[np.ndarray], list[np.ndarray]]] = [([], []) for _ in range(conditions)]
    with EpisodeDataset(images) as ds:
        for i in range(len(ds)):
            ep = ds.load(i)
            c = int(ep.reset_options["condition"])
            if ep.states.shape[1] < cols["joint_velocities"].stop:
                raise ValueError(
                    f"{images} holds no joint velocities (recorded before they were stored); delete it so "
                    "that stage 2 records its rollouts again"
                )
            if c >= conditions:
                continue
            builder.reset()
            proprio = np.concatenate([ep.joints, ep.states[:, cols["joint_velocities"]]], axis=1)
            tip = ep.states[:, cols["tip"]]
            X = np.stack([builder.recorded(proprio[t], tip[t], ep.images[t]) for t in range(len(ep.images))])
            per[c][0].append(X)
            per[c][1].append(ep.actions.astype(np.float64))
    return [(np.stack(xs), np.stack(us)) for xs, us in per]


def _r2(y: np.ndarray, pred: np.ndarray) -> float:
    return float(1.0 - (y - pred).var(0).sum() / max(y.var(0).sum(), 1e-12))


def run_rl(
    config: RLConfig,
    encoder_dir: str | None = None,
    encoder_kind: Literal["cae", "spatial"] = "spatial",
    smoothness: bool = True,
    image_rollouts: int = 10,
    encoder_epochs: int = 10,
    video: str | None = None,
    progress: bool = True,
    oracle_iterations: int | None = None,
) -> dict[str, Any]:
    """``visuomotor rl``: one state kind; ``vision`` runs the whole pipeline (stages 1-4), its stage 1
    for ``oracle_iterations`` (default: ``config.iterations``) and stage 4 for ``config.iterations``.
    With ``config.gps`` a last stage (:func:`gps_stage`) trains one policy from the controllers: oracle
    and blind then write the learner's stage to ``OUT/controllers/`` and the policy's to ``OUT/gps/``.

    NumPy's and SciPy's BLAS and PyTorch run on one thread throughout (:func:`~visuomotor.rl.learner.one_thread`):
    the learner's matrices are small, so a second thread costs more than it gives, and the result, the
    encoder's training included, then does not depend on the machine's core count or ``OMP_NUM_THREADS``."""
    with one_thread():
        return _run_rl(
            config,
            encoder_dir,
            encoder_kind,
            smoothness,
            image_rollouts,
            encoder_epochs,
            video,
            progress,
            oracle_iterations,
        )


def _run_rl(
    config: RLConfig,
    encoder_dir: str | None,
    encoder_kind: Literal["cae", "spatial"],
    smoothness: bool,
    image_rollouts: int,
    encoder_epochs: int,
    video: str | None,
    progress: bool,
    oracle_iterations: int | None,
) -> dict[str, Any]:
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    task = make_task(config.env, render=config.state == "vision" or video is not None)
    try:
        if config.state != "vision":
            builder = StateBuilder(task, config.state)
            if config.gps:  # the learner in OUT/controllers/, then guided policy search from it
                doc, controllers = _stage(config, task, builder, "controllers", progress=progress)
                doc, controllers = gps_stage(
                    config, task, builder, doc, out / "controllers", controllers, progress=progress
                )
                atomic_write_json(out / "results.json", doc)
            else:
                doc = train_stage(config, task, builder, progress=progress)
                controllers = load_controllers(out / "controllers")
        else:
            oracle_builder = StateBuilder(task, "oracle")
            stage1 = replace(config, iterations=oracle_iterations or config.iterations)
            oracle_doc, oracle_ctrl = _stage(stage1, task, oracle_builder, "oracle", progress=progress)
            images = out / "images.h5"
            collect_images(config, task, oracle_builder, oracle_ctrl, images, image_rollouts)
            enc_dir = Path(encoder_dir) if encoder_dir else out / "encoder"
            if encoder_dir is None and not (enc_dir / "model.safetensors").is_file():
                train_stage3_encoder(config, images, enc_dir, encoder_kind, smoothness, encoder_epochs, progress)
            from visuomotor.encoders import load_encoder

            probe_path = out / "encoder_probe.json"
            if not probe_path.is_file():
                atomic_write_json(probe_path, object_probe(enc_dir, images))
            builder = StateBuilder(task, "vision", load_encoder(enc_dir))
            targets = [goal_features(task, builder, c) for c in range(task.n_conditions)]
            rng = np.random.default_rng([config.seed, 4])
            # One noise-free rollout per condition gives the object's mean path for the fold.
            inits, start_rollouts = [], 1
            for c, ctrl in enumerate(oracle_ctrl):
                r = rollout(task, oracle_builder, ctrl, c, rng, config.perturbation, noise=False)
                inits.append(vision_init(ctrl, oracle_builder.layout, builder, r.X[:, oracle_builder.layout["object"]]))
            prior_data = None
            if config.vision_prior == "images":
                prior_data = stage2_trajectories(builder, images, min(config.initial_conditions, task.n_conditions))
            step_mults = None
            if config.vision_step == "inherit":  # stage 1's multiplier at its last update, per condition
                step_mults = [h[-1]["step_mult"] for h in oracle_doc["history"]]
            vision_doc, controllers = _stage(
                replace(config, samples=config.vision_samples or config.samples),
                task,
                builder,
                "vision",
                controllers=inits,
                feature_targets=targets,
                prior_data=prior_data,
                step_mults=step_mults,
                progress=progress,
            )
            # Image collection used image_rollouts per condition; the fold's object path one more.
            doc = dict(vision_doc)
            doc["trials_per_condition"] = (
                oracle_doc["trials_per_condition"]
                + image_rollouts
                + start_rollouts
                + vision_doc["trials_per_condition"]
            )
            doc["stages"] = {
                "oracle": {k: oracle_doc[k] for k in JSON_KEYS},
                "image_rollouts_per_condition": image_rollouts,
                "encoder": str(enc_dir),
                "vision": {k: vision_doc[k] for k in (*JSON_KEYS, "unseen") if k in vision_doc},
            }
            if encoder_dir is None and (out / "encoder_candidates.json").is_file():
                doc["stages"]["encoder_candidates"] = json.loads((out / "encoder_candidates.json").read_text())
            doc["feature_targets"] = [t.tolist() for t in targets]
            if config.gps:  # stage 5, from stage 4's controllers
                doc, controllers = gps_stage(
                    config,
                    task,
                    builder,
                    doc,
                    out / "vision",
                    controllers,
                    feature_targets=targets,
                    progress=progress,
                )
            atomic_write_json(out / "results.json", doc)
        atomic_write_json(
            out / "run_config.json",
            {"config": asdict(config), "encoder": encoder_dir, "encoder_kind": encoder_kind, "smoothness": smoothness},
        )
        if video is not None:
            write_rollout_video(config, task, builder, controllers, video)
    finally:
        task.close()
    return doc


def write_rollout_video(
    config: RLConfig, task: GymTask, builder: StateBuilder, controllers: list[LinearGaussianController], path: str
) -> None:
    """The final controller of every condition (noise-free), with the feature points drawn (vision)."""
    import torch

    from visuomotor.data.video import write_video
    from visuomotor.encoders.spatial import SpatialAutoencoder

    rng = np.random.default_rng([config.seed, 5])
    encoder = getattr(builder, "encoder", None)
    frames = []
    for c, ctrl in enumerate(controllers):
        r = rollout(task, builder, ctrl, c, rng, config.perturbation, noise=False, images=True)
        assert r.images is not None
        for img in r.images:
            big = np.kron(img, np.ones((4, 4, 1), dtype=np.uint8))
            if isinstance(encoder, SpatialAutoencoder):  # the kept points, in image coordinates [-1, 1]
                with torch.no_grad():
                    chw = encoder.preprocess(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None])
                    pts = encoder.selected(encoder.raw_features(chw))[0].reshape(-1, 2).numpy()
                for x, y in pts:
                    px = int(np.clip((x + 1) / 2 * (big.shape[1] - 1), 2, big.shape[1] - 3))
                    py = int(np.clip((y + 1) / 2 * (big.shape[0] - 1), 2, big.shape[0] - 3))
                    big[py - 2 : py + 3, px - 2 : px + 3] = (255, 255, 0)
            frames.append(big)
    write_video(path, frames)


def train_stage3_encoder(
    config: RLConfig,
    images: Path,
    enc_dir: Path,
    encoder_kind: Literal["cae", "spatial"],
    smoothness: bool,
    epochs: int,
    progress: bool,
) -> dict[str, Any] | None:
    """Stage 3: the encoder issue's ``train_encoder`` on the stage-2 images, unchanged. With
    ``config.encoder_candidates`` K > 1 (spatial only) K encoders of seeds ``seed + 1000 k`` train for
    ``encoder_candidate_epochs`` in ``OUT/encoder_candidates/k``; the one of highest
    ``encoders.train.candidate_score`` resumes to ``epochs`` there and is copied to ``enc_dir``. The scores are
    kept in ``OUT/encoder_candidates.json`` as each is known, so a killed run picks up where it was.
    Returns that document (``None`` for a single encoder)."""
    from visuomotor.encoders.train import EncoderTrainConfig, train_candidates, train_encoder

    base = EncoderTrainConfig(
        data=str(images),
        out=str(enc_dir),
        model=encoder_kind,
        smoothness=smoothness,
        epochs=epochs,
        seed=config.seed,
        # The documented RL figures (docs/rl.md) were measured without colour jitter and with the paper's
        # linear decoder alone.
        colour_jitter=0.0,
        sprites=False,
        min_presence=RL_MIN_PRESENCE,
        points=RL_POINTS,
        candidates=config.encoder_candidates if encoder_kind == "spatial" else 1,
        candidate_epochs=config.encoder_candidate_epochs,
    )
    if base.candidates == 1:
        train_encoder(base, resume=False, progress=progress)
        return None
    root = enc_dir.parent / "encoder_candidates"
    doc, _ = train_candidates(base, root, enc_dir.parent / "encoder_candidates.json", progress)
    return doc


def object_probe(encoder_dir: str | Path, images: str | Path) -> dict[str, Any]:
    """How well each feature point of a spatial encoder follows the object and the tip in the stage-2
    rollouts: R^2 of an affine fit of the object's (tip's) world xy from the point's image xy."""
    import torch

    from visuomotor.encoders import load_encoder
    from visuomotor.encoders.spatial import SpatialAutoencoder
    from visuomotor.encoders.train import encode_all
    from visuomotor.evaluation.encoder_eval import LinearProbe

    encoder = load_encoder(encoder_dir)
    if not isinstance(encoder, SpatialAutoencoder):
        return {"points": [], "note": "not a spatial encoder"}
    frames, obs = _stage2_frames(images)
    o, p = obs[:, :2], obs[:, 2:4]  # object and tip xy
    torch.set_flush_denormal(True)
    raw = encode_all(encoder, torch.from_numpy(frames).permute(0, 3, 1, 2))
    pts = raw.numpy().reshape(len(raw), -1, 2)

    def r2(x: np.ndarray, y: np.ndarray) -> float:
        return _r2(y, LinearProbe().fit(x, y).predict(x))

    kept = set(encoder.kept_indices)
    rows = [
        {"index": k, "kept": k in kept, "r2_object": r2(pts[:, k], o), "r2_tip": r2(pts[:, k], p)}
        for k in range(pts.shape[1])
    ]
    return {"points": rows, "best_kept_r2_object": max((r["r2_object"] for r in rows if r["kept"]), default=None)}
