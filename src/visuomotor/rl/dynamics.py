"""Linear-Gaussian dynamics fitted per time step with a GMM prior (Finn et al. 2016, sec. IV-A;
docs/methods.md B2; the prior of Levine et al.'s guided policy search).

Per time step t the samples' tuples ``z = [x_t, u_t, x_{t+1}]`` give an empirical mean and covariance;
a normal-inverse-Wishart prior ``(mu0, Phi, m, n0)`` read off a Gaussian mixture over *all* tuples seen
so far regularises them (the conjugate update)::

    Sigma = (Phi + N S + N m / (N + m) (mu - mu0)(mu - mu0)^T) / (N + n0)

and conditioning ``Sigma`` on ``[x_t, u_t]`` gives ``F_t``, ``f_t`` and the noise covariance. With many
samples the data dominate; with few, the prior (what the robot did elsewhere in state space) fills in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from scipy.special import logsumexp

from visuomotor.rl.controller import LinearDynamics


@dataclass
class GMM:
    """A full-covariance Gaussian mixture fitted by EM, warm-started from its previous fit."""

    max_clusters: int = 20
    min_points_per_cluster: int = 40
    iterations: int = 50
    warm_iterations: int = 4
    tol: float = 1e-4
    reg: float = 1e-6
    mu: np.ndarray | None = None
    sigma: np.ndarray | None = None
    logw: np.ndarray | None = None
    log_likelihood: list[float] = field(default_factory=list)

    def _log_gauss(self, X: np.ndarray) -> np.ndarray:
        """``log N(X_i | mu_k, sigma_k)`` -> ``[N, K]`` (Cholesky factors cached per fit)."""
        assert self.mu is not None and self.sigma is not None
        if getattr(self, "_chol_of", None) is not self.sigma:
            self._chol = np.linalg.cholesky(self.sigma)
            self._logdet = 2.0 * np.log(np.diagonal(self._chol, axis1=1, axis2=2)).sum(1)
            self._chol_of = self.sigma
        d = X.shape[1]
        out = np.empty((len(X), len(self.mu)))
        for k in range(len(self.mu)):
            sol = scipy.linalg.solve_triangular(self._chol[k], (X - self.mu[k]).T, lower=True, check_finite=False)
            out[:, k] = -0.5 * ((sol**2).sum(0) + self._logdet[k] + d * np.log(2 * np.pi))
        return out

    def fit(self, X: np.ndarray, rng: np.random.Generator) -> GMM:
        """EM on ``X [N, D]``. Starts from the previous clusters when their number still fits the data
        (warm start), else from a random assignment."""
        n, d = X.shape
        k = int(max(1, min(self.max_clusters, n // self.min_points_per_cluster)))
        scale = np.diag(np.cov(X, rowvar=False)).mean() if n > 1 else 1.0
        reg = self.reg * max(scale, 1e-12) * np.eye(d)
        if self.mu is None or len(self.mu) != k or self.mu.shape[1] != d:
            resp = np.zeros((n, k))
            resp[np.arange(n), rng.integers(0, k, n)] = 1.0
        else:
            assert self.logw is not None
            logp = self._log_gauss(X) + self.logw[None]
            resp = np.exp(logp - logsumexp(logp, axis=1, keepdims=True))
        self.log_likelihood = []
        prev = -np.inf
        warm = self.mu is not None and len(self.mu) == k and self.mu.shape[1] == d
        for _ in range(self.warm_iterations if warm else self.iterations):
            # M step
            nk = resp.sum(0) + 1e-10
            self.logw = np.log(nk / n)
            self.mu = (resp.T @ X) / nk[:, None]
            diff = X[None] - self.mu[:, None]  # [K, N, D]
            weighted = diff * resp.T[:, :, None]
            self.sigma = np.matmul(np.swapaxes(weighted, 1, 2), diff) / nk[:, None, None] + reg
            self.sigma = 0.5 * (self.sigma + np.swapaxes(self.sigma, 1, 2))
            # E step
            logp = self._log_gauss(X) + self.logw[None]
            norm = logsumexp(logp, axis=1, keepdims=True)
            ll = float(norm.sum())
            self.log_likelihood.append(ll)
            resp = np.exp(logp - norm)
            if abs(ll - prev) <= self.tol * max(abs(ll), 1.0):
                break
            prev = ll
        return self

    def moments_by_group(self, groups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of the mixture re-weighted by each group of points (the cluster weights are
        the group's average posterior responsibility): ``groups [G, n, D]`` -> ``[G, D]``, ``[G, D, D]``."""
        assert self.mu is not None and self.sigma is not None and self.logw is not None
        g, n, d = groups.shape
        logp = self._log_gauss(groups.reshape(g * n, d)) + self.logw[None]
        logr = (logp - logsumexp(logp, axis=1, keepdims=True)).reshape(g, n, -1)
        w = np.exp(logsumexp(logr, axis=1) - np.log(n))  # [G, K]
        w = w / w.sum(1, keepdims=True)
        mu0 = w @ self.mu  # [G, D]
        within = np.einsum("gk,kij->gij", w, self.sigma, optimize=True)
        second = np.einsum("gk,ki,kj->gij", w, self.mu, self.mu, optimize=True)
        return mu0, within + second - np.einsum("gi,gj->gij", mu0, mu0)


@dataclass
class DynamicsPrior:
    """The GMM prior over ``[x, u, x']`` tuples of the last ``max_samples`` trajectories.

    ``strength`` is the prior's weight in pseudo-samples (``m = n0 = strength``, ``Phi = strength *
    Sigma_prior``): 1 means the prior counts like one extra trajectory at each time step.
    """

    max_samples: int = 20
    strength: float = 1.0
    gmm: GMM = field(default_factory=GMM)
    X: np.ndarray | None = None
    U: np.ndarray | None = None

    def update(self, X: np.ndarray, U: np.ndarray, rng: np.random.Generator) -> None:
        """Add trajectories ``X [N, T, dx]``, ``U [N, T, du]`` and refit the mixture (warm start)."""
        self.X = X if self.X is None else np.concatenate([self.X, X])[-self.max_samples :]
        self.U = U if self.U is None else np.concatenate([self.U, U])[-self.max_samples :]
        z = tuples(self.X, self.U)
        self.gmm.fit(z.reshape(-1, z.shape[2]), rng)

    def evaluate_steps(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """NIW parameters ``(mu0, Phi, m, n0)`` of every time step of the tuples ``Z [N, T, D]`` at once:
        ``[T, D]``, ``[T, D, D]`` and the prior strength twice."""
        mu0, phi = self.gmm.moments_by_group(np.swapaxes(Z, 0, 1))
        return mu0, self.strength * phi, self.strength, self.strength


def tuples(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``[x_t, u_t, x_{t+1}]`` of every sample and step: ``[N, T - 1, 2 dx + du]``."""
    return np.concatenate([X[:, :-1], U[:, :-1], X[:, 1:]], axis=2)


def niw_regression(
    Z: np.ndarray, n_in: int, prior: tuple[np.ndarray, np.ndarray, float, float] | None = None, reg: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-time-step linear-Gaussian regression of the last columns of ``Z [N, T, D]`` on its first
    ``n_in``: ``z_out ~ N(F_t z_in + f_t, cov_t)`` from the samples' mean and covariance at each step,
    with ``prior = (mu0 [T, D], Phi [T, D, D], m, n0)`` the NIW posterior (module docstring) in place of
    the empirical covariance. ``reg`` is added to the input block before conditioning. Vectorised over
    time; returns ``F [T, D - n_in, n_in]``, ``f [T, D - n_in]``, ``cov [T, D - n_in, D - n_in]``."""
    n = Z.shape[0]
    mu = Z.mean(0)  # [T, D]
    diff = Z - mu[None]
    emp = np.einsum("nti,ntj->tij", diff, diff, optimize=True) / n
    if prior is not None:
        mu0, phi, m, n0 = prior
        d0 = mu - mu0
        sig = (phi + n * emp + (n * m) / (n + m) * np.einsum("ti,tj->tij", d0, d0)) / (n + n0)
    else:
        sig = emp
    sig = 0.5 * (sig + np.swapaxes(sig, 1, 2))
    sig[:, :n_in, :n_in] += reg * np.eye(n_in)
    s_in = sig[:, :n_in, :n_in]
    s_cross = sig[:, :n_in, n_in:]
    F = np.swapaxes(np.linalg.solve(s_in, s_cross), 1, 2)
    f = mu[:, n_in:] - np.einsum("tij,tj->ti", F, mu[:, :n_in])
    cov = sig[:, n_in:, n_in:] - F @ s_in @ np.swapaxes(F, 1, 2)
    return F, f, 0.5 * (cov + np.swapaxes(cov, 1, 2))


def fit_dynamics(X: np.ndarray, U: np.ndarray, prior: DynamicsPrior | None = None, reg: float = 1e-6) -> LinearDynamics:
    """Per-time-step linear-Gaussian dynamics from samples ``X [N, T, dx]``, ``U [N, T, du]``.

    With ``prior`` the NIW posterior covariance (module docstring) replaces the empirical one; ``reg`` is
    added to the ``[x, u]`` block before conditioning (:func:`niw_regression`). Vectorised over time.
    """
    n, _, dx = X.shape
    Z = tuples(X, U)
    F, f, cov = niw_regression(Z, dx + U.shape[2], None if prior is None else prior.evaluate_steps(Z), reg)
    x0 = X[:, 0]
    x0_mu = x0.mean(0)
    x0_cov = np.cov(x0, rowvar=False, bias=True).reshape(dx, dx) + 1e-6 * np.eye(dx) if n > 1 else 1e-6 * np.eye(dx)
    return LinearDynamics(F, f, cov, x0_mu, x0_cov)
