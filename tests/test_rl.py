"""The trajectory-centric learner (docs/methods.md B2): LQR, KL bound, dynamics with GMM prior, costs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import scipy.linalg

from visuomotor.rl.controller import LinearDynamics, LinearGaussianController, controller_kl, trajectory_distribution
from visuomotor.rl.costs import ActionCost, DistanceCost, SumCost, quadratic_approximation
from visuomotor.rl.dynamics import GMM, DynamicsPrior, fit_dynamics
from visuomotor.rl.lqr import QuadraticCost, backward_pass, kl_constrained_update


def _linear_system(T: int = 20, dx: int = 4, du: int = 2, seed: int = 0):
    rng = np.random.default_rng(seed)
    A = np.eye(dx) + 0.1 * rng.standard_normal((dx, dx))
    B = 0.5 * rng.standard_normal((dx, du))
    F = np.repeat(np.hstack([A, B])[None], T - 1, axis=0)
    f = np.repeat((0.05 * rng.standard_normal(dx))[None], T - 1, axis=0)
    dyn = LinearDynamics(F, f, np.repeat(1e-4 * np.eye(dx)[None], T - 1, 0), rng.standard_normal(dx), 1e-3 * np.eye(dx))
    Q, R = np.diag(rng.uniform(0.5, 2.0, dx)), np.diag(rng.uniform(0.1, 1.0, du))
    Cm = np.zeros((T, dx + du, dx + du))
    Cm[:, :dx, :dx], Cm[:, dx:, dx:] = Q, R
    cost = QuadraticCost(Cm, np.zeros((T, dx + du)), np.zeros(T))
    return dyn, cost, A, B, Q, R, f[0]


def test_lqr_equals_riccati_solution():
    T, dx, du = 20, 4, 2
    dyn, cost, A, B, Q, R, c = _linear_system(T, dx, du)
    ctrl = backward_pass(cost, dyn)
    # Textbook finite-horizon discrete Riccati recursion with an affine term.
    P, p = np.zeros((dx, dx)), np.zeros(dx)
    for t in range(T - 1, -1, -1):
        if t == T - 1:
            Kt, kt = np.zeros((du, dx)), np.zeros(du)
            P_new, p_new = Q, np.zeros(dx)
        else:
            S = R + B.T @ P @ B
            Kt = -np.linalg.solve(S, B.T @ P @ A)
            kt = -np.linalg.solve(S, B.T @ (P @ c + p))
            Acl = A + B @ Kt
            P_new = Q + Kt.T @ R @ Kt + Acl.T @ P @ Acl
            p_new = Kt.T @ R @ kt + Acl.T @ (P @ (B @ kt + c) + p)
        np.testing.assert_allclose(ctrl.K[t], Kt, atol=1e-8)
        np.testing.assert_allclose(ctrl.k[t], kt, atol=1e-8)
        P, p = P_new, p_new
    # Stationary limit: a long horizon converges to the discrete algebraic Riccati equation.
    dyn_l, cost_l, *_ = _linear_system(200, dx, du)
    P_inf = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_inf = -np.linalg.solve(R + B.T @ P_inf @ B, B.T @ P_inf @ A)
    np.testing.assert_allclose(backward_pass(cost_l, dyn_l).K[0], K_inf, atol=1e-6)


def _old_controller(T: int, dx: int, du: int, var: float = 1.0) -> LinearGaussianController:
    return LinearGaussianController(np.zeros((T, du, dx)), np.zeros((T, du)), np.repeat(var * np.eye(du)[None], T, 0))


@pytest.mark.parametrize("bound", [0.5, 5.0])
def test_kl_bound_is_met_when_active(bound):
    T, dx, du = 20, 4, 2
    dyn, cost, *_ = _linear_system(T, dx, du)
    old = _old_controller(T, dx, du)
    unconstrained = backward_pass(cost, dyn)
    mu, sig = trajectory_distribution(unconstrained, dyn)
    assert controller_kl(unconstrained, old, mu, sig).sum() > bound  # the bound is active
    res = kl_constrained_update(cost, dyn, old, bound)
    assert 0.8 * bound <= res.kl <= 1.2 * bound
    mu_n, sig_n = trajectory_distribution(res.controller, dyn)
    mu_o, sig_o = trajectory_distribution(old, dyn)
    assert cost.expected(mu_n, sig_n) < cost.expected(mu_o, sig_o)


def test_step_adaptation_compares_predicted_and_actual_improvement():
    """``adapt_step``: predicted = c_prev(p_prev) - c_prev(p); the actual improvement is the change of
    the samples' mean cost; ``mult = predicted / (2 max(1e-4, predicted - actual))`` in [0.1, 5] scales
    the step."""
    from visuomotor.rl.learner import ConditionState, LearnerConfig, adapt_step

    def state() -> ConditionState:
        st = ConditionState(controller=None, prior=None)  # type: ignore[arg-type]
        st.last_cost, st.predicted_old, st.predicted_new = 120.0, 100.0, 60.0  # predicted improvement 40
        return st

    config = LearnerConfig()
    st = state()
    adapt_step(st, 100.0, config)  # actual 120 - 100 = 20: mult = 40 / (2 * 20) = 1
    assert st.step_mult == pytest.approx(1.0)
    st = state()
    adapt_step(st, 90.0, config)  # actual 30: mult = 40 / (2 * 10) = 2
    assert st.step_mult == pytest.approx(2.0)
    st = state()
    adapt_step(st, 70.0, config)  # actual 50 > predicted: mult = 40 / (2e-4), capped at 5
    assert st.step_mult == pytest.approx(5.0)
    st = state()
    adapt_step(st, 130.0, config)  # worse than before: actual -10, mult = 40 / (2 * 50)
    assert st.step_mult == pytest.approx(40 / 100)
    st = state()
    st.step_mult = 0.02
    adapt_step(st, 300.0, config)  # 40 / 440 = 0.09 -> 0.1 (floor), 0.002, held at min_step_mult
    assert st.step_mult == pytest.approx(config.min_step_mult)


def test_non_positive_definite_quu_gives_positive_definite_update():
    T, dx, du = 10, 3, 2
    dyn, cost, *_ = _linear_system(T, dx, du)
    cost.Cm[:, dx, dx] = -5.0  # Q_uu with a negative eigenvalue
    old = _old_controller(T, dx, du)
    res = kl_constrained_update(cost, dyn, old, 1.0)
    assert np.all(np.linalg.eigvalsh(res.controller.cov) > 0)
    assert np.isfinite(res.controller.K).all() and res.eta > 1.0


def test_dynamics_fit_recovers_known_linear_dynamics_and_prior_pulls_with_few_samples():
    rng = np.random.default_rng(0)
    dx, du, T = 3, 2, 12
    A = np.array([[1.0, 0.1, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 0.95]])
    B = np.array([[0.0, 0.1], [0.5, 0.0], [0.0, 0.3]])

    def simulate(n, A, B):
        X, U = np.zeros((n, T, dx)), rng.standard_normal((n, T, du))
        X[:, 0] = rng.standard_normal((n, dx))
        for t in range(T - 1):
            X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T + 1e-3 * rng.standard_normal((n, dx))
        return X, U

    X, U = simulate(200, A, B)
    dyn = fit_dynamics(X, U)
    np.testing.assert_allclose(dyn.F[3], np.hstack([A, B]), atol=0.02)
    # Few samples (fewer than dimensions): a prior fitted on plenty of data of the same system fills in.
    prior = DynamicsPrior(strength=10.0, gmm=GMM(max_clusters=1))
    prior.update(*simulate(50, A, B), rng)
    Xf, Uf = simulate(3, A, B)
    err_plain = np.abs(fit_dynamics(Xf, Uf).F - np.hstack([A, B])).mean()
    err_prior = np.abs(fit_dynamics(Xf, Uf, prior).F - np.hstack([A, B])).mean()
    assert err_prior < 0.5 * err_plain
    # A strong prior from a *different* system pulls the estimate towards that system.
    A2 = A + 0.3
    strong = DynamicsPrior(strength=1e4, gmm=GMM(max_clusters=1))
    strong.update(*simulate(50, A2, B), rng)
    F_strong = fit_dynamics(Xf, Uf, strong).F
    assert np.abs(F_strong[:, :, :dx] - A2).mean() < np.abs(F_strong[:, :, :dx] - A).mean()


def test_gmm_separates_well_separated_clusters():
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    X = np.concatenate([c + 0.3 * rng.standard_normal((200, 2)) for c in centres])
    gmm = GMM(max_clusters=3, min_points_per_cluster=10).fit(X, rng)
    found = gmm.mu[np.argsort(gmm.mu[:, 0] + 2 * gmm.mu[:, 1])]
    np.testing.assert_allclose(found, centres[[0, 1, 2]], atol=0.1)
    np.testing.assert_allclose(np.exp(gmm.logw), 1 / 3, atol=0.01)
    assert all(b >= a - 1e-6 for a, b in zip(gmm.log_likelihood, gmm.log_likelihood[1:], strict=False))


def test_cost_derivatives_match_finite_differences():
    rng = np.random.default_rng(2)
    T, dx, du = 4, 5, 3
    A = rng.standard_normal((2, dx))
    cost = SumCost(
        [
            DistanceCost(A, np.array([0.1, -0.2]), weight=2.0, l2=1.0, l1=0.5, alpha=1e-2, final_weight=3.0),
            ActionCost(weight=0.1),
        ]
    )
    x, u = rng.standard_normal((T, dx)), rng.standard_normal((T, du))
    d = cost(x, u)
    eps = 1e-6
    for i in range(dx):
        e = np.zeros(dx)
        e[i] = eps
        num = (cost(x + e, u).l - cost(x - e, u).l) / (2 * eps)
        np.testing.assert_allclose(d.lx[:, i], num, rtol=1e-5, atol=1e-7)
        num2 = (cost(x + e, u).lx - cost(x - e, u).lx) / (2 * eps)
        np.testing.assert_allclose(d.lxx[:, :, i], num2, rtol=1e-4, atol=1e-6)
    for i in range(du):
        e = np.zeros(du)
        e[i] = eps
        num = (cost(x, u + e).l - cost(x, u - e).l) / (2 * eps)
        np.testing.assert_allclose(d.lu[:, i], num, rtol=1e-5, atol=1e-7)
    # The absolute-form expansion reproduces the cost at the point it was taken.
    quad = quadratic_approximation(cost, x[None], u[None])
    z = np.concatenate([x, u], 1)
    val = 0.5 * np.einsum("ti,tij,tj->t", z, quad.Cm, z) + (quad.cv * z).sum(1) + quad.cc
    np.testing.assert_allclose(val, d.l, atol=1e-9)


def test_reacher_oracle_reaches_target_and_is_reproducible(tmp_path):
    from visuomotor.cli import main

    out = tmp_path / "reacher"
    args = ["rl", "--env", "Reacher-v5", "--state", "oracle", "--out", str(out), "--iterations", "10"]
    assert main([*args, "--json", str(tmp_path / "r.json"), "--quiet"]) == 0
    doc = json.loads((tmp_path / "r.json").read_text())
    assert set(doc) >= {"final_distance_cm", "trials_per_condition", "cost_per_iteration"}
    assert doc["final_distance_cm"]["mean"] <= 2.0
    assert doc["trials_per_condition"] == 50 and len(doc["cost_per_iteration"]) == 10
    assert doc["cost_per_iteration"][-1] < doc["cost_per_iteration"][0]
    assert (out / "controllers" / "config.json").is_file() and (out / "curves.png").is_file()


def test_same_seed_same_controller(tmp_path):
    from visuomotor.rl.run import config_for_env, load_controllers, train_stage
    from visuomotor.rl.state import StateBuilder
    from visuomotor.rl.tasks import GymTask

    task = GymTask("Reacher-v5")
    try:
        ctrls = []
        for name in ("a", "b"):
            cfg = config_for_env(
                "Reacher-v5", out=str(tmp_path / name), iterations=2, initial_conditions=1, test_rollouts=1
            )
            train_stage(cfg, task, StateBuilder(task, "oracle"), progress=False)
            ctrls.append(load_controllers(tmp_path / name / "controllers")[0])
    finally:
        task.close()
    np.testing.assert_array_equal(ctrls[0].K, ctrls[1].K)
    np.testing.assert_array_equal(ctrls[0].k, ctrls[1].k)
    assert not np.allclose(ctrls[0].K[0], 0)  # the learner did change the initial controller


def test_keep_best_returns_the_sampled_controller_with_the_lowest_cost(tmp_path):
    from visuomotor.rl.run import config_for_env, initial_controller, load_controllers, train_stage
    from visuomotor.rl.state import StateBuilder
    from visuomotor.rl.tasks import GymTask

    task = GymTask("Reacher-v5")
    try:
        builder = StateBuilder(task, "oracle")
        docs, ctrls = {}, {}
        for keep, iters in (("best", 1), ("best", 3), ("last", 3)):
            cfg = config_for_env(
                "Reacher-v5",
                out=str(tmp_path / f"{keep}{iters}"),
                iterations=iters,
                initial_conditions=2,
                test_rollouts=1,
                keep=keep,
            )
            docs[keep, iters] = train_stage(cfg, task, builder, progress=False)
            ctrls[keep, iters] = load_controllers(tmp_path / f"{keep}{iters}" / "controllers")
        start = initial_controller(task, builder, 0, cfg)
    finally:
        task.close()
    # One iteration: the only sampled controller is the initial one (the update is never kept).
    np.testing.assert_array_equal(ctrls["best", 1][0].k, start.k)
    for c, hist in enumerate(docs["best", 3]["history"]):
        assert docs["best", 3]["kept_iteration"][c] == int(np.argmin([h["cost"] for h in hist]))
    assert docs["last", 3]["kept_iteration"] == [3, 3]
    assert not np.array_equal(ctrls["last", 3][0].k, start.k)
    with pytest.raises(ValueError, match="keep"):
        config_for_env("Reacher-v5", keep="first")


@pytest.mark.slow  # ~30 s; make test keeps the GPS stage test and test_recorded_steps_give_the_live_states
def test_vision_pipeline_stages_and_trial_count(tmp_path):
    """Stages 1-4 on Reacher at a tiny size: every stage writes its folder, trials count every rollout,
    and a rerun reuses the stages instead of training again."""
    from visuomotor.cli import main
    from visuomotor.data.episodes import EpisodeDataset
    from visuomotor.rl.pipeline import RL_POINTS, run_rl
    from visuomotor.rl.run import config_for_env

    cfg = config_for_env(
        "Reacher-v5", state="vision", out=str(tmp_path / "v"), iterations=2, initial_conditions=1, test_rollouts=2
    )
    doc = run_rl(cfg, image_rollouts=3, encoder_epochs=1, progress=False, video=str(tmp_path / "v.gif"))
    out = tmp_path / "v"
    for stage in ("oracle", "vision"):
        assert (out / stage / "controllers" / "config.json").is_file() and (out / stage / "results.json").is_file()
    assert (out / "encoder" / "model.safetensors").is_file() and (tmp_path / "v.gif").is_file()
    probe = json.loads((out / "encoder_probe.json").read_text())
    assert len(probe["points"]) == RL_POINTS and all(r["r2_tip"] <= 1.0 for r in probe["points"])
    with EpisodeDataset(out / "images.h5") as ds:
        assert len(ds) == 3 and ds.task_graph is None
    # 2 iterations x 5 samples (stage 1) + 3 image rollouts + 1 mean-path rollout + 2 x 5 (stage 4)
    assert doc["trials_per_condition"] == 10 + 3 + 1 + 10
    assert doc["state_dim"] > 8  # joints, velocities, tip, tip velocity + feature points and velocities
    stamp = (out / "vision" / "controllers" / "model.safetensors").stat().st_mtime_ns
    # The same run from the command line reuses every stage and counts the same trials.
    args = ["rl", "--env", "Reacher-v5", "--state", "vision", "--out", str(out), "--iterations", "2"]
    args += ["--stage1-iterations", "2", "--image-rollouts", "3", "--initial-conditions", "1"]
    assert main([*args, "--set", "test_rollouts=2", "--json", str(tmp_path / "v.json"), "--quiet"]) == 0
    again = json.loads((tmp_path / "v.json").read_text())
    assert again["final_distance_cm"] == doc["final_distance_cm"] and again["trials_per_condition"] == 24
    assert (out / "vision" / "controllers" / "model.safetensors").stat().st_mtime_ns == stamp

    def stages_1_to_3(folder):  # a run folder holding this run's stages 1-3: only stage 4 runs there
        folder.mkdir()
        for name in ("oracle", "encoder"):
            shutil.copytree(out / name, folder / name)
        shutil.copyfile(out / "images.h5", folder / "images.h5")
        return folder

    # Stage 4 again on the same stages 1-3 with the three options of its start: its dynamics prior seeded
    # by the stage-2 rollouts (no trial more), the KL step multiplier stage 1 ended with (a new learner
    # starts at 1), and its own samples per iteration: 2 iterations x 3 samples instead of 2 x 5.
    inherited = stages_1_to_3(tmp_path / "s")
    args[args.index(str(out))] = str(inherited)
    sets = ["--test-rollouts", "2", "--vision-prior", "images", "--vision-step", "inherit", "--vision-samples", "3"]
    assert main([*args, *sets, "--quiet"]) == 0
    assert json.loads((inherited / "vision" / "results.json").read_text())["prior_trajectories"] == [3]
    assert json.loads((inherited / "results.json").read_text())["trials_per_condition"] == 10 + 3 + 1 + 6
    stage1 = json.loads((inherited / "oracle" / "results.json").read_text())["history"]
    first = json.loads((inherited / "vision" / "results.json").read_text())["history"][0][0]
    assert first["step_mult"] == stage1[0][-1]["step_mult"] != 1.0
    assert stage1[0][0]["step_mult"] == 1.0  # the same base bound, scaled by the inherited multiplier
    assert first["kl_bound"] == pytest.approx(first["step_mult"] * stage1[0][0]["kl_bound"])


def test_recorded_steps_give_the_live_states(tmp_path):
    """``StateBuilder.recorded`` rebuilds a rollout's vision states from its joints, velocities, tip and
    images exactly; ``stage2_trajectories`` replays an image file per condition."""
    from visuomotor.encoders import build_encoder
    from visuomotor.rl.pipeline import collect_images, stage2_trajectories
    from visuomotor.rl.run import config_for_env, initial_controller, rollout
    from visuomotor.rl.state import StateBuilder
    from visuomotor.rl.tasks import GymTask

    cfg = config_for_env("Reacher-v5", out=str(tmp_path))
    task = GymTask("Reacher-v5", render=True)
    try:
        encoder = build_encoder("spatial", {"image_size": 64, "channels": (8, 8, 4)}).eval()
        vision, oracle = StateBuilder(task, "vision", encoder), StateBuilder(task, "oracle")
        ctrl = initial_controller(task, oracle, 0, cfg)
        ctrl.K[:] = 0.0  # open loop: the same torques whatever the state kind
        open_loop = LinearGaussianController(np.zeros((ctrl.T, ctrl.du, vision.dim)), ctrl.k, ctrl.cov)
        live = rollout(task, vision, open_loop, 0, np.random.default_rng(0), cfg.perturbation, images=True)
        n = task.spec.arm_joints
        vision.reset()
        replay = np.stack([vision.recorded(live.X[t, : 2 * n], live.tip[t], live.images[t]) for t in range(ctrl.T)])
        np.testing.assert_allclose(replay, live.X, atol=1e-12)
        collect_images(cfg, task, oracle, [ctrl], tmp_path / "images.h5", 2)
        ((X, U),) = stage2_trajectories(vision, tmp_path / "images.h5", 1)
        assert X.shape == (2, task.spec.horizon, vision.dim) and U.shape == (2, task.spec.horizon, task.du)
        with pytest.raises(ValueError, match="object"):
            oracle.recorded(live.X[0, : 2 * n], live.tip[0])
    finally:
        task.close()


def test_pusher_initial_controller_pushes_with_a_level_palm():
    """The Pusher initial controller's inverse kinematics keeps the palm level at the object's height,
    so its noise-free rollout moves the object several cm towards the goal (an upright palm caught the
    object with one finger and moved it ~1-5 cm sideways)."""
    import mujoco

    from visuomotor.rl.run import PUSH_HEIGHT, config_for_env, initial_controller, push_tip_target, rollout
    from visuomotor.rl.state import StateBuilder
    from visuomotor.rl.tasks import GymTask

    task = GymTask("Pusher-v5")
    try:
        task.reset(0, np.zeros(2), seed=0)
        target = push_tip_target(task, 0, np.zeros(2))
        direction = np.append(np.asarray(task.spec.goal_xy) - target[:2], 0.0)
        q = task.joint_target(target, forward=direction)
        data = mujoco.MjData(task.model)
        data.qpos[:] = task.data.qpos
        data.qpos[:7] = q
        mujoco.mj_kinematics(task.model, data)
        axes = data.xmat[task.tip_id].reshape(3, 3)
        assert abs(axes[2, 2]) > 0.95  # the palm's normal is vertical: the palm lies flat
        assert np.linalg.norm(data.xpos[task.tip_id] - target) < 0.02 and target[2] == PUSH_HEIGHT

        builder = StateBuilder(task, "oracle")
        ctrl = initial_controller(task, builder, 0, config_for_env("Pusher-v5"))
        run = rollout(task, builder, ctrl, 0, np.random.default_rng(0), 0.0, noise=False)
    finally:
        task.close()
    start = np.linalg.norm(run.object_xy[0] - run.goal_xy)
    assert start - run.final_distance > 0.05, (start, run.final_distance)


def test_fetch_push_task_pushes_the_block_and_shows_it_in_the_goal_image(tmp_path):
    """``rl --env fetch-push``: the gripper's position is the task's joints and Fetch's Cartesian command
    its action; the initial controller rises, goes over the block's far side, down and pushes (the block
    moves towards the goal, noise-free, no learning; it is not touched before the push, at any start in
    the 2 cm perturbation, with the exploration noise); the goal image shows the block at the goal, in front of
    the gripper; and two learner iterations run through the CLI."""
    from visuomotor.cli import main
    from visuomotor.rl.run import config_for_env, initial_controller, rollout
    from visuomotor.rl.state import StateBuilder
    from visuomotor.rl.tasks import make_task

    task = make_task("fetch-push", render=True)
    try:
        builder = StateBuilder(task, "oracle")
        assert builder.dim == 3 + 3 + 3 + 3 + 2 + 2 and task.du == 3
        goal = np.asarray(task.spec.goal_xy)
        ctrls = [initial_controller(task, builder, c, config_for_env("fetch-push")) for c in range(4)]
        for c in (2, 3):
            run = rollout(task, builder, ctrls[c], c, np.random.default_rng(0), 0.0, noise=False)
            start = np.linalg.norm(np.asarray(task.spec.conditions[c]) - goal)
            assert run.final_distance < start - 0.05 and np.all(np.abs(run.U) <= 1.0)
        rng = np.random.default_rng(1)
        for c, ctrl in enumerate(ctrls):  # the push starts at 30% of the horizon, 8 cm over the block before
            for _ in range(3):
                run = rollout(task, builder, ctrl, c, rng, 0.02)
                assert np.linalg.norm(run.object_xy[: int(0.3 * ctrl.T)] - run.object_xy[0], axis=1).max() < 1e-3
        # The goal image shows the block on the goal, not hidden by the gripper: taking it away changes
        # more than 10 pixels (of 64 x 64; the block is about 5 px across).
        task.pose_goal(0)
        assert np.linalg.norm(task.object_xy() - goal) < 1e-3
        assert np.linalg.norm(task.tip()[:2] - goal) < 0.06
        with_block = task.render().astype(int)
        task.wrapper.place_block(0.25, -0.25)
        assert (np.abs(task.render().astype(int) - with_block).sum(-1) > 60).sum() > 10
    finally:
        task.close()
    out = tmp_path / "fp"
    args = ["rl", "--env", "fetch-push", "--state", "oracle", "--out", str(out), "--iterations", "2"]
    assert main([*args, "--initial-conditions", "2", "--test-rollouts", "2", "--quiet"]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["trials_per_condition"] == 10 and doc["env"] == "fetch-push" and len(doc["per_condition_cm"]) == 2


def test_cost_time_profiles_and_the_pusher_target_ramp():
    """``time_weights``' profiles; Pusher's blind and vision target terms count only at the last step
    (a constant one drew the tip straight to the push end, past the object)."""
    from visuomotor.rl.costs import time_weights
    from visuomotor.rl.run import CostWeights, config_for_env, make_cost
    from visuomotor.rl.state import StateBuilder
    from visuomotor.rl.tasks import GymTask

    np.testing.assert_array_equal(time_weights(4, 5.0, "constant"), [1, 1, 1, 5])
    np.testing.assert_allclose(time_weights(4, 5.0, "quadratic"), [1 / 16, 4 / 16, 9 / 16, 5])
    np.testing.assert_array_equal(time_weights(4, 5.0, "final"), [0, 0, 0, 5])
    with pytest.raises(ValueError, match="target_ramp"):
        CostWeights(target_ramp="linear")
    with pytest.raises(TypeError):  # a removed option is refused, not ignored
        CostWeights(feature_ramp="final")  # type: ignore[call-arg]

    config = config_for_env("Pusher-v5", state="blind")
    assert config.costs.target_ramp == "final"
    task = GymTask("Pusher-v5")
    try:
        builder = StateBuilder(task, "blind")
        cost = make_cost(task, builder, 0, config.costs, task.spec.horizon, None)
        T = task.spec.horizon
        x = np.zeros((T, builder.dim))
        d = cost(x, np.zeros((T, task.du)))
    finally:
        task.close()
    # No torque and no target term before the last step: only the final step has a state gradient.
    assert np.all(d.lx[:-1] == 0) and np.any(d.lx[-1] != 0)


def test_candidate_score_is_the_sharpest_moving_kept_point():
    from visuomotor.encoders.train import candidate_score

    rows = [
        {"index": 0, "kept": True, "presence_mean": 1.0, "position_std": 0.05},  # on the table: static
        {"index": 1, "kept": True, "presence_mean": 0.9, "position_std": 0.2},  # sharp and moving: 0.18
        {"index": 2, "kept": True, "presence_mean": 0.02, "position_std": 0.3},  # diffuse
        {"index": 3, "kept": False, "presence_mean": 1.0, "position_std": 0.4},  # not kept: not counted
    ]
    assert candidate_score({"points": rows}) == pytest.approx(0.18)
    assert candidate_score({"points": rows[3:]}) == 0.0


@pytest.mark.slow  # ~45 s; the vision pipeline test (also slow) covers stage 3 at a smaller size
def test_encoder_candidates_continue_the_best_scored_one_as_a_straight_run(small_dataset, tmp_path):
    """Stage 3 with K candidates: each trains a few epochs under its own seed, the best-scored one
    resumes to the full epochs and is the encoder, bit for bit the same as that seed's uninterrupted
    run; the scores are kept, so a run killed before the copy picks up without training them again."""
    from dataclasses import replace

    import torch

    from visuomotor.encoders.train import candidate_score
    from visuomotor.rl.pipeline import train_stage3_encoder
    from visuomotor.rl.run import RLConfig
    from visuomotor.training.checkpoint import load_tensors

    cfg = RLConfig(env="Pusher-v5", state="vision", seed=3, encoder_candidates=2, encoder_candidate_epochs=1)
    enc = tmp_path / "run" / "encoder"
    enc.parent.mkdir()
    doc = train_stage3_encoder(cfg, small_dataset, enc, "spatial", True, 2, progress=False)
    assert doc is not None and [c["seed"] for c in doc["candidates"]] == [3, 1003]
    scores = [c["score"] for c in doc["candidates"]]
    assert doc["chosen"] == int(np.argmax(scores)) and all(s >= 0 for s in scores)
    assert json.loads((tmp_path / "run" / "encoder_candidates.json").read_text()) == doc
    chosen = doc["candidates"][doc["chosen"]]
    # The chosen seed's single encoder, trained straight through (encoder_candidates=1).
    straight = tmp_path / "straight" / "encoder"
    single = replace(cfg, seed=chosen["seed"], encoder_candidates=1)
    assert train_stage3_encoder(single, small_dataset, straight, "spatial", True, 2, progress=False) is None
    a, b = load_tensors(enc / "model.safetensors"), load_tensors(straight / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((enc / "keypoints.json").read_text()) == json.loads((straight / "keypoints.json").read_text())
    # Killed after the choice, before the copy: the scores are reused and the result is the same.
    shutil.rmtree(enc)
    stamp = (tmp_path / "run" / "encoder_candidates" / "0" / "keypoints.json").stat().st_mtime_ns
    assert train_stage3_encoder(cfg, small_dataset, enc, "spatial", True, 2, progress=False) == doc
    assert all(torch.equal(load_tensors(enc / "model.safetensors")[k], b[k]) for k in b)
    if doc["chosen"] != 0:  # the other candidate was not trained again
        assert (tmp_path / "run" / "encoder_candidates" / "0" / "keypoints.json").stat().st_mtime_ns == stamp
    assert candidate_score(json.loads((enc / "keypoints.json").read_text())) >= 0
    # A CAE has no points to score: one encoder, as before.
    assert train_stage3_encoder(cfg, small_dataset, tmp_path / "cae" / "encoder", "cae", True, 1, False) is None
    assert not (tmp_path / "cae" / "encoder_candidates").exists()
    with pytest.raises(ValueError, match="encoder_candidates"):
        RLConfig(encoder_candidates=0)


@pytest.mark.slow  # 5-7 minutes; make test keeps the GPS stage test; test-all the smaller vision pipeline
def test_rl_demo_quick_end_to_end(tmp_path):
    """``demo --pipeline spatial-rl --quick``: every state kind on Pusher, the results in the documented
    form, every rollout counted, the report's table and the vision video."""
    from visuomotor.rl.demo import VARIANTS, RLDemoConfig, run_rl_demo

    out = tmp_path / "rl"
    run_rl_demo(RLDemoConfig(out=str(out), quick=True), progress=False)
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["states"]) == set(VARIANTS)
    for name, r in doc["states"].items():
        assert np.isfinite(r["final_distance_cm"]["mean"]) and r["final_distance_cm"]["std"] >= 0
        assert np.isfinite(r["unseen_distance_cm"]["mean"])
        if name == "oracle_gps":  # the oracle run's 3 x 5 rollouts, then 2 GPS iterations x 5
            assert r["trials_per_condition"] == 25 and len(r["cost_per_iteration"]) == 2
            assert r["kept_iteration"] == 1  # iteration 0 samples the controllers: the policy sampled at 1
            continue
        # quick: 3 iterations x 5 rollouts; vision 2 x 5 (stage 1) + 4 image rollouts + 1 fold rollout + 2 x 8
        assert r["trials_per_condition"] == (31 if name.startswith("vision") else 15)
        assert len(r["cost_per_iteration"]) == (2 if name.startswith("vision") else 3)
        assert len(r["kept_iteration"]) == 2 and all(0 <= i < 3 for i in r["kept_iteration"])
    report = (out / "report.md").read_text()
    assert all(f"| {name} |" in report for name in VARIANTS)
    assert (out / "vision" / "final.mp4").stat().st_size > 0
    # Pusher's stage 3 chose each spatial encoder from three seeds; the CAE has no points to score.
    for name in ("vision", "vision_no_smoothness"):
        cands = json.loads((out / name / "encoder_candidates.json").read_text())
        assert [c["seed"] for c in cands["candidates"]] == [0, 1000, 2000] and cands["chosen"] in (0, 1, 2)
    assert not (out / "vision_cae" / "encoder_candidates.json").exists()
    # oracle_gps started from the oracle run's controllers: the same learner stage, not a new one.
    oracle = json.loads((out / "oracle" / "results.json").read_text())
    assert json.loads((out / "oracle_gps" / "controllers" / "results.json").read_text()) == oracle


def test_one_thread_pins_blas_and_torch_and_restores_them():
    """``learner.one_thread`` (around the whole ``rl`` pipeline) runs BLAS and PyTorch on one thread, so
    the vision rows do not follow the environment's thread count; both are restored on exit, error or not."""
    import torch
    from threadpoolctl import threadpool_info

    from visuomotor.rl.learner import one_thread

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with pytest.raises(RuntimeError, match="inside"), one_thread():
            assert torch.get_num_threads() == 1
            assert all(p["num_threads"] == 1 for p in threadpool_info() if p["user_api"] == "blas")
            raise RuntimeError("inside")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_the_environment_presets_give_the_settings_the_figures_were_measured_with():
    """``configs/rl/<env>.json``: the settings of docs/rl.md's tables, and nothing else changed."""
    from dataclasses import asdict

    from visuomotor.rl.run import RLConfig, config_for_env

    base = asdict(RLConfig())
    expected = {
        "Pusher-v5": {
            "kp": 10.0,
            "kd": 1.0,
            "init_variance": 0.1,
            "keep": "best",
            "vision_prior": "images",
            "vision_step": "inherit",
            "vision_samples": 8,
            "encoder_candidates": 3,
            "gps_step": "inherit",
            "costs": {**base["costs"], "tip_object": 0.1, "target_ramp": "final"},
            "policy": {**base["policy"], "hidden": 128},
        },
        "Reacher-v5": {
            "kp": 2.0,
            "kd": 0.5,
            "init_variance": 1.0,
            "keep": "best",
            "learner": {**base["learner"], "kl_step": 2.0},
            "costs": {**base["costs"], "l2": 10.0},
        },
        "fetch-push": {
            "kp": 10.0,
            "kd": 0.2,
            "init_variance": 0.01,
            "keep": "best",
            "learner": {**base["learner"], "kl_step": 3.0, "prior_strength": 10.0},
            "vision_prior": "images",
            "vision_step": "inherit",
            "vision_samples": 8,
            "encoder_candidates": 3,
            "costs": {**base["costs"], "tip_object": 0.1, "target_ramp": "final"},
        },
    }
    for env, changed in expected.items():
        assert asdict(config_for_env(env)) == {**base, "env": env, **changed}, env
    assert config_for_env("Pusher-v5", seed=3, samples=None).seed == 3  # overrides; None keeps the preset


def test_the_rl_demo_presets_give_the_documented_trial_counts():
    from dataclasses import asdict

    from visuomotor.rl.demo import RLDemoConfig, RLDemoSettings

    full, quick = asdict(RLDemoConfig().settings()), asdict(RLDemoConfig(quick=True).settings())
    assert full == {
        "iterations": 20,
        "vision_stage1": 10,
        "vision_stage4": 11,
        "initial_conditions": 4,
        "test_rollouts": 10,
        "image_rollouts": 10,
        "epochs": 10,
        "gps_iterations": 10,
    }
    assert quick == {
        "iterations": 3,
        "vision_stage1": 2,
        "vision_stage4": 2,
        "initial_conditions": 2,
        "test_rollouts": 3,
        "image_rollouts": 4,
        "epochs": 2,
        "gps_iterations": 2,
    }
    with pytest.raises(ValueError, match="integer >= 1"):
        RLDemoSettings(epochs=0)


def test_controllers_are_a_checkpoint_folder_and_old_files_convert(tmp_path):
    from safetensors.numpy import save_file

    from visuomotor.rl.controller import LinearGaussianController
    from visuomotor.rl.run import load_controllers, save_controllers
    from visuomotor.training.checkpoint import CheckpointError

    rng = np.random.default_rng(0)
    ctrls = [
        LinearGaussianController(rng.normal(size=(4, 2, 3)), rng.normal(size=(4, 2)), np.tile(np.eye(2), (4, 1, 1)))
        for _ in range(2)
    ]
    save_controllers(tmp_path / "controllers", ctrls)
    for a, b in zip(load_controllers(tmp_path / "controllers"), ctrls, strict=True):
        assert all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ("K", "k", "cov"))  # float64, bit for bit
    doc = json.loads((tmp_path / "controllers" / "config.json").read_text())
    assert doc["kind"] == "controllers" and doc["config"] == {"count": 2, "T": 4, "du": 2, "dx": 3}
    doc["config"]["count"] = 3
    (tmp_path / "controllers" / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="do not hold the controllers"):
        load_controllers(tmp_path / "controllers")
    old = tmp_path / "old"  # a stage folder from before: controllers.safetensors
    old.mkdir()
    save_file(
        {f"c{i}.{n}": getattr(c, n) for i, c in enumerate(ctrls) for n in ("K", "k", "cov")},
        str(old / "controllers.safetensors"),
    )
    back = load_controllers(old / "controllers")
    assert len(back) == 2 and np.array_equal(back[1].K, ctrls[1].K) and (old / "controllers" / "config.json").is_file()
