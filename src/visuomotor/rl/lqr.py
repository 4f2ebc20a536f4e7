"""KL-constrained LQR on fitted linear-Gaussian dynamics (Finn et al. 2016, sec. IV-A; docs/methods.md B2).

The update solves ``min_p E_p[sum_t l(x_t, u_t)]  s.t.  sum_t KL(p(u_t|x_t) || p_old(u_t|x_t)) <= eps``
through its Lagrangian: the LQR backward pass runs on the augmented cost ``l / eta - log p_old(u | x)``,
and the dual variable ``eta`` is found by bracketing in log space until the KL lies within 10% of
``eps`` (or the bound is inactive at the smallest ``eta``). A ``Q_uu`` that is not positive definite
raises ``eta`` (the previous controller's precision then dominates), never an exception to the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from visuomotor.rl.controller import LinearDynamics, LinearGaussianController, controller_kl, trajectory_distribution


class NotPositiveDefiniteError(np.linalg.LinAlgError):
    """``Q_uu`` of the backward pass is not positive definite at this ``eta``."""


@dataclass
class QuadraticCost:
    """``l_t(z) = 0.5 z^T Cm_t z + cv_t^T z + cc_t`` with ``z = [x; u]`` (absolute, not around a point)."""

    Cm: np.ndarray
    cv: np.ndarray
    cc: np.ndarray

    def expected(self, mu: np.ndarray, sigma: np.ndarray) -> float:
        """``E[sum_t l_t(z_t)]`` for ``z_t ~ N(mu_t, sigma_t)``."""
        quad = 0.5 * np.einsum("ti,tij,tj->t", mu, self.Cm, mu) + 0.5 * np.einsum("tij,tji->t", self.Cm, sigma)
        return float((quad + np.einsum("ti,ti->t", self.cv, mu) + self.cc).sum())


def backward_pass(
    cost: QuadraticCost,
    dyn: LinearDynamics,
    old: LinearGaussianController | None = None,
    eta: float = 1.0,
) -> LinearGaussianController:
    """LQR backward (Riccati) recursion; with ``old`` on the KL-augmented cost ``Cm / eta + PKL``.

    ``Q_t = C_t + F_t^T V_{t+1} F_t``; ``K_t = -Q_uu^{-1} Q_ux``, ``k_t = -Q_uu^{-1} q_u``; the new
    controller's covariance is ``Q_uu^{-1}`` (the maximum-entropy solution of the Lagrangian).
    Raises :class:`NotPositiveDefiniteError` when ``Q_uu`` is not positive definite.
    """
    T, n = cost.cv.shape
    dx = dyn.x0_mu.shape[0]
    du = n - dx
    Cm, cv = cost.Cm.copy(), cost.cv.copy()
    if old is not None:
        P = old.inv_cov
        PK = np.einsum("tuv,tvx->tux", P, old.K)
        pkl_m = np.zeros_like(Cm)
        pkl_m[:, :dx, :dx] = np.einsum("tux,tuy->txy", old.K, PK)
        pkl_m[:, :dx, dx:] = -np.swapaxes(PK, 1, 2)
        pkl_m[:, dx:, :dx] = -PK
        pkl_m[:, dx:, dx:] = P
        pkl_v = np.concatenate([np.einsum("tux,tu->tx", PK, old.k), -np.einsum("tuv,tv->tu", P, old.k)], axis=1)
        Cm = Cm / eta + pkl_m
        cv = cv / eta + pkl_v
    K = np.zeros((T, du, dx))
    k = np.zeros((T, du))
    cov = np.zeros((T, du, du))
    Vxx = np.zeros((dx, dx))
    Vx = np.zeros(dx)
    for t in range(T - 1, -1, -1):
        Qtt = Cm[t].copy()
        Qt = cv[t].copy()
        if t < T - 1:
            F, f = dyn.F[t], dyn.f[t]
            Qtt += F.T @ Vxx @ F
            Qt += F.T @ (Vx + Vxx @ f)
        Qtt = 0.5 * (Qtt + Qtt.T)
        Quu, Qux, Qu = Qtt[dx:, dx:], Qtt[dx:, :dx], Qt[dx:]
        try:
            L = np.linalg.cholesky(Quu)
        except np.linalg.LinAlgError as exc:
            raise NotPositiveDefiniteError(f"Q_uu not positive definite at t={t}, eta={eta:.3g}") from exc
        inv_L = np.linalg.inv(L)
        inv_Quu = inv_L.T @ inv_L
        K[t] = -inv_Quu @ Qux
        k[t] = -inv_Quu @ Qu
        cov[t] = inv_Quu
        Vxx = Qtt[:dx, :dx] + Qtt[:dx, dx:] @ K[t]
        Vxx = 0.5 * (Vxx + Vxx.T)
        Vx = Qt[:dx] + Qtt[:dx, dx:] @ k[t]
    return LinearGaussianController(K, k, cov)


@dataclass
class DualResult:
    controller: LinearGaussianController
    eta: float
    kl: float
    iterations: int
    expected_cost: float


def kl_constrained_update(
    cost: QuadraticCost,
    dyn: LinearDynamics,
    old: LinearGaussianController,
    kl_bound: float,
    eta: float = 1.0,
    min_eta: float = 1e-8,
    max_eta: float = 1e16,
    tolerance: float = 0.1,
    max_iterations: int = 50,
) -> DualResult:
    """The new controller with ``sum_t KL(new || old)`` within ``tolerance`` of ``kl_bound``.

    Bracketing on ``log eta`` (the dual of the KL constraint): too much KL raises the lower bracket,
    too little lowers the upper one; the next ``eta`` is the geometric mean of the bracket, limited to
    a factor of 10 per step. A non-positive-definite ``Q_uu`` counts as "too much" (raise ``eta``).
    """
    eta = float(np.clip(eta, min_eta, max_eta))
    lo, hi = min_eta, max_eta
    best: tuple[LinearGaussianController, float, float] | None = None
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 - reported after the loop
        try:
            new = backward_pass(cost, dyn, old, eta)
        except NotPositiveDefiniteError:
            lo = eta
            eta = min(math.sqrt(lo * hi), 10.0 * lo)
            continue
        mu, sigma = trajectory_distribution(new, dyn)
        kl = float(controller_kl(new, old, mu, sigma).sum())
        best = (new, eta, kl)
        if abs(kl - kl_bound) <= tolerance * kl_bound:
            break
        if kl < kl_bound:  # too conservative: lower eta
            hi = eta
            if eta <= min_eta * (1 + 1e-6):
                break  # the bound is inactive even for the plain LQR solution
            eta = max(math.sqrt(lo * hi), 0.1 * hi)
        else:
            lo = eta
            if eta >= max_eta * (1 - 1e-6):
                break
            eta = min(math.sqrt(lo * hi), 10.0 * lo)
    if best is None:  # not even eta = max_eta gave a positive-definite Q_uu: keep the old controller
        mu, sigma = trajectory_distribution(old, dyn)
        return DualResult(old, max_eta, 0.0, it, cost.expected(mu, sigma))
    new, eta, kl = best
    mu, sigma = trajectory_distribution(new, dyn)
    return DualResult(new, eta, kl, it, cost.expected(mu, sigma))
