"""Costs with analytic first and second derivatives (Finn et al. 2016, sec. V; docs/methods.md B2).

A cost term maps a trajectory ``x [T, dx]``, ``u [T, du]`` to ``l [T]`` and its derivatives
``lx [T, dx]``, ``lu [T, du]``, ``lxx [T, dx, dx]``, ``luu [T, du, du]``, ``lux [T, du, dx]``; terms add.
The distance term of the guided-policy-search code is

    l(d) = 0.5 * l2 * d^2 + 0.5 * l1 * log(alpha + d^2),   d = ||A x - b||_w

(quadratic far away, a sharp log well near zero that rewards getting *exactly* there).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from visuomotor.rl.lqr import QuadraticCost


@dataclass
class Derivatives:
    l: np.ndarray
    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    luu: np.ndarray
    lux: np.ndarray

    @classmethod
    def zeros(cls, T: int, dx: int, du: int) -> Derivatives:
        z = np.zeros
        return cls(z(T), z((T, dx)), z((T, du)), z((T, dx, dx)), z((T, du, du)), z((T, du, dx)))

    def __add__(self, other: Derivatives) -> Derivatives:
        return Derivatives(*(getattr(self, k) + getattr(other, k) for k in ("l", "lx", "lu", "lxx", "luu", "lux")))


Ramp = Literal["constant", "quadratic", "final"]
RAMPS: tuple[str, ...] = get_args(Ramp)


def time_weights(T: int, final_weight: float, ramp: str = "constant") -> np.ndarray:
    """Per-step multipliers: ``constant`` (1 every step), ``quadratic`` (``((t + 1) / T)^2``, rising to 1)
    or ``final`` (0 except the last step), the last step multiplied by ``final_weight`` in every case."""
    if ramp not in RAMPS:
        raise ValueError(f"ramp must be one of {list(RAMPS)}, got {ramp!r}")
    if ramp == "constant":
        w = np.ones(T)
    elif ramp == "quadratic":
        w = (np.arange(1, T + 1) / T) ** 2
    else:
        w = np.zeros(T)
    w[-1] = final_weight
    return w


@dataclass
class ActionCost:
    """``0.5 * weight * sum_i w_i u_i^2`` (torque penalty)."""

    weight: float = 1e-3
    per_dim: np.ndarray | None = None

    def __call__(self, x: np.ndarray, u: np.ndarray) -> Derivatives:
        T, dx = x.shape
        du = u.shape[1]
        w = self.weight * (np.ones(du) if self.per_dim is None else np.asarray(self.per_dim, dtype=np.float64))
        d = Derivatives.zeros(T, dx, du)
        d.l = 0.5 * (u**2 * w).sum(1)
        d.lu = u * w
        d.luu = np.repeat(np.diag(w)[None], T, axis=0)
        return d


@dataclass
class DistanceCost:
    """``weight_t * (0.5 l2 d^2 + 0.5 l1 log(alpha + d^2))`` with ``d^2 = sum_i w_i (A x - b)_i^2``.

    ``A [k, dx]`` selects (or differences) state entries, e.g. tip minus object; ``b [k]`` or ``[T, k]``
    is the target. Second derivative (Gauss-Newton in ``A``, exact in ``d``)::

        d2l/dr2 = (l2 + l1 / (alpha + d^2)) W - 2 l1 / (alpha + d^2)^2 (W r)(W r)^T,   r = A x - b
    """

    A: np.ndarray
    b: np.ndarray
    weight: float = 1.0
    l2: float = 1.0
    l1: float = 0.0
    alpha: float = 1e-5
    per_dim: np.ndarray | None = None
    ramp: str = "constant"
    final_weight: float = 1.0
    name: str = field(default="distance")

    def residual(self, x: np.ndarray) -> np.ndarray:
        return x @ np.asarray(self.A, dtype=np.float64).T - np.asarray(self.b, dtype=np.float64)

    def __call__(self, x: np.ndarray, u: np.ndarray) -> Derivatives:
        T, dx = x.shape
        du = u.shape[1]
        A = np.asarray(self.A, dtype=np.float64)
        k = A.shape[0]
        w = np.ones(k) if self.per_dim is None else np.asarray(self.per_dim, dtype=np.float64)
        tw = self.weight * time_weights(T, self.final_weight, self.ramp)
        r = self.residual(x)  # [T, k]
        wr = r * w
        d2 = (r * wr).sum(1)
        inv = 1.0 / (self.alpha + d2)
        out = Derivatives.zeros(T, dx, du)
        out.l = tw * (0.5 * self.l2 * d2 + 0.5 * self.l1 * np.log(self.alpha + d2))
        g = (self.l2 + self.l1 * inv)[:, None] * wr  # dl/dr
        H = (self.l2 + self.l1 * inv)[:, None, None] * np.diag(w)[None] - (2 * self.l1 * inv**2)[
            :, None, None
        ] * np.einsum("ti,tj->tij", wr, wr)
        out.lx = tw[:, None] * (g @ A)
        out.lxx = tw[:, None, None] * (A.T[None] @ H @ A[None])
        return out


@dataclass
class SumCost:
    """A weighted sum of cost terms."""

    terms: list

    def __call__(self, x: np.ndarray, u: np.ndarray) -> Derivatives:
        total = Derivatives.zeros(x.shape[0], x.shape[1], u.shape[1])
        for term in self.terms:
            total = total + term(x, u)
        return total

    def value(self, x: np.ndarray, u: np.ndarray) -> float:
        """Total cost of one trajectory."""
        return float(self(x, u).l.sum())


def quadratic_approximation(cost: SumCost, X: np.ndarray, U: np.ndarray) -> QuadraticCost:
    """Second-order expansion of ``cost`` around each sample ``X [N, T, dx]``, ``U [N, T, du]``,
    rewritten in absolute form (``l(z) ~ 0.5 z^T Cm z + cv^T z + cc``) and averaged over the samples."""
    n, T, dx = X.shape
    du = U.shape[2]
    nz = dx + du
    Cm = np.zeros((T, nz, nz))
    cv = np.zeros((T, nz))
    cc = np.zeros(T)
    for i in range(n):
        d = cost(X[i], U[i])
        cm = np.zeros((T, nz, nz))
        cm[:, :dx, :dx] = d.lxx
        cm[:, dx:, dx:] = d.luu
        cm[:, dx:, :dx] = d.lux
        cm[:, :dx, dx:] = np.swapaxes(d.lux, 1, 2)
        z = np.concatenate([X[i], U[i]], axis=1)
        g = np.concatenate([d.lx, d.lu], axis=1)
        cmz = np.einsum("tij,tj->ti", cm, z)
        Cm += cm
        cv += g - cmz
        cc += d.l - np.einsum("ti,ti->t", g, z) + 0.5 * np.einsum("ti,ti->t", z, cmz)
    return QuadraticCost(Cm / n, cv / n, cc / n)
