"""Trajectory-centric RL with local linear models (Finn et al. 2016, sec. IV; docs/methods.md B2).

Per initial condition and iteration: run N rollouts of the current linear-Gaussian controller -> refit
the GMM dynamics prior on every tuple so far (warm start) -> fit per-step linear-Gaussian dynamics under
that prior -> expand the cost around the samples -> KL-constrained LQR (dual variable by bracketing) ->
adapt the KL step from the predicted versus the actual cost improvement.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from visuomotor.rl.controller import LinearGaussianController, trajectory_distribution
from visuomotor.rl.costs import SumCost, quadratic_approximation
from visuomotor.rl.dynamics import GMM, DynamicsPrior, fit_dynamics
from visuomotor.rl.lqr import DualResult, kl_constrained_update


def one_blas_thread() -> Any:
    """A context in which NumPy's and SciPy's BLAS run on one thread (PyTorch's threads untouched).

    The learner's products are of ~50 x 50 matrices over 100 time steps: on this 2-core machine one
    iteration takes 630-673 ms on one BLAS thread and 1130 ms on two (``benchmarks/bench_rl.py``
    measures both), and one thread also makes the result independent of the core count."""
    return threadpool_limits(limits=1, user_api="blas")


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """NumPy's and SciPy's BLAS (:func:`one_blas_thread`) and PyTorch's intra-op pool on one thread,
    restored on exit.

    The vision pipeline trains its encoder in PyTorch, whose float sums follow its thread count: with the
    pool pinned here, ``visuomotor rl`` and ``demo --pipeline spatial-rl`` give the documented figures
    (measured with ``OMP_NUM_THREADS=1``) whatever the environment or the core count says."""
    from visuomotor.training.loop import one_torch_thread

    with one_torch_thread(), one_blas_thread():
        yield


@dataclass
class LearnerConfig:
    """Settings of the learner (defaults follow the guided-policy-search code's where it has them)."""

    #: The KL bound per iteration before its multiplier (docs/methods.md B2: ``KL(p_new || p_old) <= eps``).
    kl_step: float = 1.0
    #: The bounds of the step multiplier that :func:`adapt_step` adapts.
    min_step_mult: float = 0.01
    max_step_mult: float = 10.0
    #: Weight of the GMM prior in the dynamics fit (its pseudo-count scale).
    prior_strength: float = 1.0
    #: Rollouts per condition the dynamics prior keeps (the most recent).
    prior_max_samples: int = 20
    #: The GMM prior's most clusters, and the fewest points per cluster it allows.
    gmm_clusters: int = 20
    gmm_min_points: int = 40

    def __post_init__(self) -> None:
        if not self.kl_step > 0:
            raise ValueError(f"LearnerConfig.kl_step must be positive, got {self.kl_step}")


@dataclass
class ConditionState:
    """Everything the learner keeps per initial condition between iterations."""

    controller: LinearGaussianController
    prior: DynamicsPrior
    eta: float = 1.0
    step_mult: float = 1.0
    last_cost: float | None = None
    predicted_new: float | None = None
    predicted_old: float | None = None
    history: list[dict[str, float]] = field(default_factory=list)


def adapt_step(state: ConditionState, actual_cost: float, config: LearnerConfig) -> None:
    """KL step from predicted vs actual improvement (the GPS code's rule, the actual improvement measured
    on the samples)::

        predicted = c_prev(p_prev) - c_prev(p),  actual = cost(p_prev's samples) - cost(p's samples)
        mult = predicted / (2 * max(1e-4, predicted - actual)),  clipped to [0.1, 5]

    ``c_prev`` is the previous iteration's model-based (Laplace) estimate, ``p`` the controller just
    sampled and ``p_prev`` the one before it; ``actual_cost`` is the mean cost of ``p``'s samples.
    Accurate predictions (actual ~ predicted) double the step; a worse actual cost shrinks it.
    """
    if state.last_cost is None or state.predicted_new is None or state.predicted_old is None:
        return
    predicted = state.predicted_old - state.predicted_new
    actual = state.last_cost - actual_cost
    mult = predicted / (2.0 * max(1e-4, predicted - actual))
    mult = float(np.clip(mult, 0.1, 5.0))
    state.step_mult = float(np.clip(mult * state.step_mult, config.min_step_mult, config.max_step_mult))


def update_condition(
    state: ConditionState,
    X: np.ndarray,
    U: np.ndarray,
    cost: SumCost,
    config: LearnerConfig,
    rng: np.random.Generator,
) -> DualResult:
    """One learner iteration for one condition from its new samples ``X [N, T, dx]``, ``U [N, T, du]``."""
    actual = float(np.mean([cost.value(x, u) for x, u in zip(X, U, strict=True)]))
    state.prior.update(X, U, rng)
    dyn = fit_dynamics(X, U, state.prior)
    quad = quadratic_approximation(cost, X, U)
    mu, sigma = trajectory_distribution(state.controller, dyn)
    predicted_old = quad.expected(mu, sigma)
    adapt_step(state, actual, config)
    T = X.shape[1]
    bound = config.kl_step * state.step_mult * T
    result = kl_constrained_update(quad, dyn, state.controller, bound, eta=state.eta)
    state.history.append(
        {
            "cost": actual,
            "kl_bound": bound,
            "kl": result.kl,
            "eta": result.eta,
            "step_mult": state.step_mult,
            "predicted_old": predicted_old,
            "predicted_new": result.expected_cost,
        }
    )
    state.controller, state.eta = result.controller, result.eta
    state.last_cost, state.predicted_old, state.predicted_new = actual, predicted_old, result.expected_cost
    return result


def new_condition_state(controller: LinearGaussianController, config: LearnerConfig) -> ConditionState:
    gmm = GMM(max_clusters=config.gmm_clusters, min_points_per_cluster=config.gmm_min_points)
    return ConditionState(
        controller, DynamicsPrior(max_samples=config.prior_max_samples, strength=config.prior_strength, gmm=gmm)
    )
