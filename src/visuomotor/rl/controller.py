"""Time-varying linear-Gaussian controllers and trajectory distributions (Finn et al. 2016, sec. IV;
docs/methods.md B2).

Notation (paper -> code): ``p(u_t | x_t) = N(K_t x_t + k_t, S_t)`` -> :class:`LinearGaussianController`
with ``K [T, du, dx]``, ``k [T, du]``, ``cov [T, du, du]``; fitted dynamics
``p(x_{t+1} | x_t, u_t) = N(F_t [x_t; u_t] + f_t, Sd_t)`` -> :class:`LinearDynamics`. Everything is
float64 and vectorised over time where the recursion allows it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Actor(Protocol):
    """What a rollout runs: a linear-Gaussian controller or the GPS network policy."""

    @property
    def T(self) -> int: ...

    @property
    def du(self) -> int: ...

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray: ...


@dataclass
class LinearGaussianController:
    """``u_t ~ N(K_t x_t + k_t, cov_t)``; ``chol`` and ``inv_cov`` are kept consistent with ``cov``."""

    K: np.ndarray
    k: np.ndarray
    cov: np.ndarray

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64)
        self.k = np.asarray(self.k, dtype=np.float64)
        self.cov = 0.5 * (np.asarray(self.cov, dtype=np.float64) + np.swapaxes(self.cov, 1, 2))
        t, du, _ = self.K.shape
        if self.k.shape != (t, du) or self.cov.shape != (t, du, du):
            raise ValueError(f"controller shapes disagree: K {self.K.shape}, k {self.k.shape}, cov {self.cov.shape}")
        self.chol = np.linalg.cholesky(self.cov)
        self.inv_cov = np.linalg.inv(self.cov)

    @property
    def T(self) -> int:
        return int(self.K.shape[0])

    @property
    def dx(self) -> int:
        return int(self.K.shape[2])

    @property
    def du(self) -> int:
        return int(self.K.shape[1])

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """The action at step ``t``: mean ``K_t x + k_t`` plus ``chol_t @ noise`` (standard normal)."""
        u = self.K[t] @ x + self.k[t]
        return u if noise is None else u + self.chol[t] @ noise


@dataclass
class LinearDynamics:
    """``x_{t+1} ~ N(F_t [x_t; u_t] + f_t, cov_t)`` for t = 0 .. T-2, plus the initial state ``N(x0_mu, x0_cov)``."""

    F: np.ndarray
    f: np.ndarray
    cov: np.ndarray
    x0_mu: np.ndarray
    x0_cov: np.ndarray


def trajectory_distribution(controller: LinearGaussianController, dyn: LinearDynamics) -> tuple[np.ndarray, np.ndarray]:
    """Forward pass: Gaussian marginals of ``[x_t; u_t]`` under the controller and linear dynamics.

    Returns ``mu [T, dx + du]`` and ``sigma [T, dx + du, dx + du]`` (the linear-Gaussian propagation of
    sec. IV-A: ``Sigma_{t+1}^x = F_t Sigma_t F_t^T + Sd_t``).
    """
    T, du, dx = controller.K.shape
    mu = np.zeros((T, dx + du))
    sigma = np.zeros((T, dx + du, dx + du))
    mx, sx = dyn.x0_mu.copy(), dyn.x0_cov.copy()
    for t in range(T):
        K = controller.K[t]
        mu[t, :dx] = mx
        mu[t, dx:] = K @ mx + controller.k[t]
        sigma[t, :dx, :dx] = sx
        sigma[t, :dx, dx:] = sx @ K.T
        sigma[t, dx:, :dx] = K @ sx
        sigma[t, dx:, dx:] = K @ sx @ K.T + controller.cov[t]
        if t < T - 1:
            mx = dyn.F[t] @ mu[t] + dyn.f[t]
            sx = dyn.F[t] @ sigma[t] @ dyn.F[t].T + dyn.cov[t]
            sx = 0.5 * (sx + sx.T)
    return mu, sigma


def controller_kl(
    new: LinearGaussianController, old: LinearGaussianController, mu: np.ndarray, sigma: np.ndarray
) -> np.ndarray:
    """Per-step ``KL(p_new(u_t | x_t) || p_old(u_t | x_t))`` averaged over ``x_t ~ N(mu_t, Sigma_t)``
    (the trajectory distribution of ``new``), ``[T]``: the quantity the KL bound limits (eq. 2)."""
    dx, du = new.dx, new.du
    dK = new.K - old.K
    dk = new.k - old.k
    mx, sx = mu[:, :dx], sigma[:, :dx, :dx]
    dmean = np.einsum("tux,tx->tu", dK, mx) + dk
    quad = np.einsum("tu,tuv,tv->t", dmean, old.inv_cov, dmean)
    tr_sx = ((old.inv_cov @ dK @ sx) * dK).sum((1, 2))
    tr_cov = np.einsum("tuv,tvu->t", old.inv_cov, new.cov)
    logdet_old = 2.0 * np.log(np.diagonal(old.chol, axis1=1, axis2=2)).sum(1)
    logdet_new = 2.0 * np.log(np.diagonal(new.chol, axis1=1, axis2=2)).sum(1)
    return np.maximum(0.5 * (tr_cov + quad + tr_sx - du + logdet_old - logdet_new), 0.0)
