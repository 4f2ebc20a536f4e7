"""Mirror-descent guided policy search (docs/methods.md B2 step 5; Montgomery & Levine 2016, as used after
Finn et al. 2016): one neural-network policy ``pi_theta(u | x)`` trained over all initial conditions
from the learner's linear-Gaussian controllers (``rl --gps``: a stage after the controllers' own, which
it starts from).

Every iteration, per condition (the on-policy variant):

1. sample ``N`` rollouts from the policy (iteration 0: from the condition's controller it starts
   from, which the policy first imitates);
2. linearise the policy around them, ``pi_bar_t(u | x) = N(K_t x + k_t, S_pi)`` (:func:`linearise`:
   per-step regression of its actions on the states under a GMM prior, as the GPS code does);
3. **C-step**: the KL-constrained LQR update of the learner with the linearised policy as the
   reference, ``min_p E_p[l]  s.t.  KL(p || pi_bar) <= eps`` (``learner.update_condition``, eq. 2 of
   Finn et al. with ``p_old`` replaced by ``pi_bar``), the KL step adapted from the predicted versus
   the actual improvement of the policy's samples;
4. **S-step**: the policy regressed onto the new controllers' means at the sample states, each
   squared error weighted by that controller's precision (the mean term of ``KL(pi || p)``;
   :func:`train_policy`); the policy's covariance is the inverse of the mean precision.

The policy's input is the state ``x_t`` (normalised with the first S-step's mean and spread) and, by
default, the time ``t / T`` **(design choice)**: the linear-Gaussian controllers it imitates are
time-varying, and Pusher's state at rest does not say when to start. The policy is a float64 MLP, so
its linearisation and the LQR share one precision.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from visuomotor.rl.config import PolicyConfig
from visuomotor.rl.controller import LinearGaussianController
from visuomotor.rl.dynamics import GMM, niw_regression
from visuomotor.rl.learner import update_condition
from visuomotor.training.checkpoint import (
    CheckpointError,
    build_and_load,
    load_state_into,
    read_checkpoint_config,
    save_checkpoint,
    typed_config,
)

if TYPE_CHECKING:  # run.py imports this module for PolicyConfig
    from visuomotor.rl.run import RLConfig
    from visuomotor.rl.state import StateBuilder
    from visuomotor.rl.tasks import GymTask

#: The ``policy.json`` format of GPS folders written before the checkpoint folders (converted on read).
LEGACY_POLICY_FORMAT = 1


class NeuralPolicy(nn.Module):
    """``pi(u | x, t) = N(mu_theta(x, t), S_pi)``: an MLP mean and one covariance for all steps.

    It acts like a :class:`LinearGaussianController` (``T``, ``du``, :meth:`act`), so the same rollout,
    test and video code runs it."""

    x_mean: torch.Tensor
    x_scale: torch.Tensor
    cov: torch.Tensor

    def __init__(self, dx: int, du: int, T: int, config: PolicyConfig) -> None:
        super().__init__()
        self.dx, self._du, self._T, self.config = dx, du, T, config
        n_in = dx + (1 if config.time_input else 0)
        layers: list[nn.Module] = []
        width = n_in
        for _ in range(config.layers):
            layers += [nn.Linear(width, config.hidden), nn.ReLU()]
            width = config.hidden
        layers.append(nn.Linear(width, du))
        self.net = nn.Sequential(*layers).double()
        self.register_buffer("x_mean", torch.zeros(dx, dtype=torch.float64))
        self.register_buffer("x_scale", torch.ones(dx, dtype=torch.float64))
        self.register_buffer("cov", torch.eye(du, dtype=torch.float64))
        self._chol = np.eye(du)

    @property
    def T(self) -> int:
        return self._T

    @property
    def du(self) -> int:
        return self._du

    def set_normalisation(self, X: np.ndarray) -> None:
        """Input mean and spread from states ``X [..., dx]`` (spread floored: constant inputs stay finite)."""
        flat = X.reshape(-1, self.dx)
        self.x_mean.copy_(torch.from_numpy(flat.mean(0)))
        self.x_scale.copy_(torch.from_numpy(np.maximum(flat.std(0), 1e-3)))

    def set_covariance(self, cov: np.ndarray) -> None:
        cov = 0.5 * (cov + cov.T)
        self.cov.copy_(torch.from_numpy(cov))
        self._chol = np.linalg.cholesky(cov)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Mean actions for states ``x [B, dx]`` at steps ``t [B]``."""
        z = (x - self.x_mean) / self.x_scale
        if self.config.time_input:
            z = torch.cat([z, (t.to(torch.float64) / self._T)[:, None]], dim=1)
        return self.net(z)

    def mean_actions(self, X: np.ndarray) -> np.ndarray:
        """Mean actions for trajectories ``X [N, T, dx]`` (step ``t`` from the position in the horizon)."""
        N, T, _ = X.shape
        t = torch.arange(T).repeat(N)
        with torch.no_grad():
            return self(torch.from_numpy(X.reshape(N * T, -1)), t).numpy().reshape(N, T, -1)

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """The action at step ``t``: the mean plus ``chol(S_pi) @ noise`` (standard normal), as a
        controller's :meth:`~LinearGaussianController.act`."""
        with torch.no_grad():
            u = self(torch.from_numpy(np.asarray(x, dtype=np.float64))[None], torch.tensor([t]))[0].numpy()
        return u if noise is None else u + self._chol @ noise


@dataclass
class PolicyPrior:
    """The GMM prior of one condition's policy linearisation (the GPS code's policy prior): a mixture
    over ``[x, mu_theta(x)]`` of the condition's last ``max_samples`` policy samples, their actions
    recomputed with the current policy each time."""

    max_samples: int = 20
    strength: float = 1.0
    gmm: GMM = field(default_factory=lambda: GMM(max_clusters=20, min_points_per_cluster=20))
    X: np.ndarray | None = None

    def update(self, X: np.ndarray, policy: NeuralPolicy, rng: np.random.Generator) -> None:
        self.X = X if self.X is None else np.concatenate([self.X, X])[-self.max_samples :]
        Z = np.concatenate([self.X, policy.mean_actions(self.X)], axis=2)
        self.gmm.fit(Z.reshape(-1, Z.shape[2]), rng)


def linearise(
    policy: NeuralPolicy, X: np.ndarray, prior: PolicyPrior | None = None, rng: np.random.Generator | None = None
) -> LinearGaussianController:
    """The policy as a time-varying linear-Gaussian controller around its samples ``X [N, T, dx]``
    (the ``pi_bar`` of the C-step): per step, the linear regression of the policy's mean actions on the
    states with the NIW prior of ``prior`` (:func:`dynamics.niw_regression`, the same conjugate update
    as the dynamics fit), covariance ``S_pi``. The regression's residual is left out (the GPS code adds
    it): it measures how far the mean is from linear, not the policy's noise, and added it feeds back
    through the C-step's covariance into the next ``S_pi``, which then grows every iteration. ``prior``
    is updated with ``X`` first; without one (``None``) the regression is the samples' own, which needs
    ``N > dx``."""
    T, dx = X.shape[1:]
    U = policy.mean_actions(X)
    Z = np.concatenate([X, U], axis=2)
    moments = None
    if prior is not None:
        prior.update(X, policy, rng if rng is not None else np.random.default_rng(0))
        mu0, phi = prior.gmm.moments_by_group(np.swapaxes(Z, 0, 1))
        moments = (mu0, prior.strength * phi, prior.strength, prior.strength)
    K, k, _ = niw_regression(Z, dx, moments)
    return LinearGaussianController(K, k, np.repeat(policy.cov.numpy()[None], T, axis=0))


def train_policy(
    policy: NeuralPolicy,
    X: list[np.ndarray],
    controllers: list[LinearGaussianController],
    config: PolicyConfig,
    rng: np.random.Generator,
    n_steps: int | None = None,
) -> float:
    """S-step: fit the policy mean to every controller's mean ``K_t x + k_t`` at its condition's sample
    states ``X[i] [N, T, dx]``, minimising ``(mu_theta - mu_p)^T P_t (mu_theta - mu_p)`` (``P_t`` the
    controller's precision, scaled to mean trace ``du`` over all pairs), i.e. the mean term of
    ``KL(pi || p)``; then ``S_pi`` = the inverse of the mean precision. The targets are not clamped to
    the action limits (the robot clamps what either sends): clamped targets would put the policy's mean
    far from the controller's for the same torque sent, and the C-step's KL would count that gap.
    Returns the final weighted loss."""
    states, targets, precisions, steps = [], [], [], []
    for Xi, ctrl in zip(X, controllers, strict=True):
        N, T, dx = Xi.shape
        states.append(Xi.reshape(N * T, dx))
        targets.append((np.einsum("tux,ntx->ntu", ctrl.K, Xi) + ctrl.k[None]).reshape(N * T, -1))
        precisions.append(
            np.broadcast_to(ctrl.inv_cov[None], (N, *ctrl.inv_cov.shape)).reshape(N * T, *ctrl.inv_cov.shape[1:])
        )
        steps.append(np.tile(np.arange(T), N))
    S, Y, P, ts = (np.concatenate(a) for a in (states, targets, precisions, steps))
    du = Y.shape[1]
    mean_prec = P.mean(0)
    policy.set_covariance(np.linalg.inv(mean_prec))
    P = P * (du / np.trace(mean_prec))
    s, y, p, tt = (torch.from_numpy(np.ascontiguousarray(a)) for a in (S, Y, P, ts))
    opt = torch.optim.Adam(policy.parameters(), lr=config.lr)
    loss = torch.zeros(())
    for _ in range(config.steps if n_steps is None else n_steps):
        idx = torch.from_numpy(rng.integers(0, len(s), size=min(config.batch, len(s))))
        d = policy(s[idx], tt[idx]) - y[idx]
        loss = torch.einsum("bu,buv,bv->b", d, p[idx], d).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        d = policy(s, tt) - y
        return float(torch.einsum("bu,buv,bv->b", d, p, d).mean())


def save_policy(folder: str | Path, policy: NeuralPolicy) -> None:
    """A checkpoint folder (``config.json`` + ``model.safetensors``: weights, normalisation, covariance)."""
    shape = {"dx": policy.dx, "du": policy.du, "T": policy.T, "policy": asdict(policy.config)}
    save_checkpoint(folder, "gps_policy", "neural_policy", shape, policy.state_dict())


def load_policy(folder: str | Path) -> NeuralPolicy:
    """The policy :func:`save_policy` wrote (its shapes checked against the weights before allocating).
    A GPS folder from before the checkpoint folders (``policy.json`` + ``policy.safetensors`` in the
    folder above) is converted on first read."""
    folder = Path(folder)
    if not folder.is_dir() and (folder.parent / "policy.json").is_file():
        _convert_legacy_policy(folder.parent, folder)
    if not folder.is_dir():
        raise CheckpointError(f"{folder} holds no policy (config.json and model.safetensors)")
    doc = read_checkpoint_config(folder, "gps_policy")
    shape = doc["config"]
    where = str(folder / "config.json")
    try:
        dx, du, horizon = int(shape["dx"]), int(shape["du"]), int(shape["T"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: missing or malformed dx, du, T ({exc})") from exc
    cfg = typed_config(PolicyConfig, shape.get("policy", {}), where)
    policy = build_and_load(lambda: NeuralPolicy(dx, du, horizon, cfg), folder / "model.safetensors")
    policy.set_covariance(policy.cov.numpy().copy())
    return policy


def _convert_legacy_policy(old: Path, folder: Path) -> None:
    """``old/policy.json`` + ``old/policy.safetensors`` (format 1) -> the checkpoint folder ``folder``."""
    from safetensors.torch import load_file

    meta = json.loads((old / "policy.json").read_text())
    if meta.get("format") != LEGACY_POLICY_FORMAT:
        raise CheckpointError(
            f"{old / 'policy.json'}: policy format {meta.get('format')!r}; this version converts {LEGACY_POLICY_FORMAT}"
        )
    policy = NeuralPolicy(meta["dx"], meta["du"], meta["T"], PolicyConfig(**meta["config"]))
    load_state_into(policy, load_file(str(old / "policy.safetensors")), str(old / "policy.safetensors"))
    save_policy(folder, policy)


def train_gps_stage(
    config: RLConfig,
    task: GymTask,
    builder: StateBuilder,
    controllers: list[LinearGaussianController] | None = None,
    feature_targets: list[np.ndarray] | None = None,
    prior_data: list[tuple[np.ndarray, np.ndarray]] | None = None,
    step_mults: list[float] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """MDGPS for ``config.iterations`` (module docstring), then the test rollouts of the policy on the
    conditions and at the task's held-out positions; the arguments are :func:`run.train_stage`'s.

    ``prior_data`` (the previous stage's last rollouts per condition, :func:`run.load_samples`) seeds
    the dynamics priors and joins the first S-step's states (its targets: the start controllers' means
    there); neither counts as a trial.

    Writes ``policy/`` (a checkpoint folder; the kept policy: of those sampled, the one whose
    rollouts had the lowest mean cost over all conditions when ``keep="best"``, else the last),
    ``controllers/`` (the last C-step's controllers), ``config.json``, ``results.json``."""
    from visuomotor.rl.run import (
        evaluate,
        evaluate_unseen,
        rollout,
        save_controllers,
        stage_document,
        stage_setup,
        write_stage,
    )

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([config.seed, 1])
    torch.manual_seed(config.seed)
    conds, states, costs = stage_setup(config, task, builder, controllers, feature_targets, prior_data, step_mults)
    T = task.spec.horizon
    policy = NeuralPolicy(builder.dim, task.du, T, config.policy)
    pol_priors = [PolicyPrior(max_samples=config.learner.prior_max_samples) for _ in conds]
    trials = dict.fromkeys(conds, 0)
    cost_curve: list[float] = []
    distance_curve: list[float] = []
    s_losses: list[float] = []
    kept: tuple[int, dict[str, torch.Tensor]] | None = None
    best = np.inf
    t0 = time.perf_counter()
    bar = tqdm(range(config.iterations), desc=f"gps {config.env} {config.state}", unit="it", disable=not progress)
    for it in bar:
        samples = []
        for c, st in zip(conds, states, strict=True):
            actor = st.controller if it == 0 or config.policy.sampling == "controllers" else policy
            rolls = [rollout(task, builder, actor, c, rng, config.perturbation) for _ in range(config.samples)]
            trials[c] += len(rolls)
            samples.append(rolls)
        X = [np.stack([r.X for r in rolls]) for rolls in samples]
        if it == 0:  # the policy first catches up with the controllers it starts from, on their samples
            first = (
                X
                if prior_data is None
                else [np.concatenate([Xp, Xi]) for (Xp, _), Xi in zip(prior_data, X, strict=True)]
            )
            policy.set_normalisation(np.concatenate(first))
            train_policy(policy, first, [st.controller for st in states], config.policy, rng, config.policy.first_steps)
        it_costs, it_dist = [], []
        for st, pp, cost, rolls, Xi in zip(states, pol_priors, costs, samples, X, strict=True):
            st.controller = linearise(policy, Xi, pp, rng)  # the C-step's reference: the policy on its samples
            Ui = np.stack([r.U for r in rolls])
            update_condition(st, Xi, Ui, cost, config.learner, rng)
            it_costs.append(st.history[-1]["cost"])
            it_dist.append(float(np.mean([r.final_distance for r in rolls])))
        if (
            it > 0 and config.policy.sampling == "policy" and float(np.mean(it_costs)) < best
        ):  # the policy just sampled, before its S-step
            best = float(np.mean(it_costs))
            kept = (it, {k: v.clone() for k, v in policy.state_dict().items()})
        s_losses.append(train_policy(policy, X, [st.controller for st in states], config.policy, rng))
        cost_curve.append(float(np.mean(it_costs)))
        distance_curve.append(float(np.mean(it_dist)))
        bar.set_postfix(
            cost=f"{cost_curve[-1]:.3g}",
            dist_cm=f"{100 * distance_curve[-1]:.1f}",
            kl_step=f"{np.mean([s.step_mult for s in states]):.2g}",
        )
    train_seconds = time.perf_counter() - t0
    kept_iteration = config.iterations
    if config.keep == "best" and kept is not None:
        kept_iteration = kept[0]
        policy.load_state_dict(kept[1])
    test = evaluate(config, task, builder, [policy] * len(conds))
    unseen = evaluate_unseen(config, task, builder, [policy] * len(conds))
    save_policy(out / "policy", policy)
    save_controllers(out / "controllers", [st.controller for st in states])
    doc = stage_document(
        config,
        builder,
        test,
        unseen,
        trials,
        cost_curve,
        distance_curve,
        train_seconds,
        kept_iteration,
        prior_data,
        states,
    )
    doc.update(policy_loss_per_iteration=s_losses, gps=True)
    write_stage(out, "gps_stage", config, builder, doc)
    return doc
