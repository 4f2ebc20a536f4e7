"""Learner speed: one iteration (GMM prior refit with warm start + per-step dynamics fit + cost expansion
+ KL-constrained LQR with its dual search) at T=100, a 40-dimensional state and 7 actions, against one
plain LQR backward pass on the same fitted model (the irreducible core) in the same run; the iteration is
timed with NumPy's BLAS on one thread (what ``visuomotor rl`` runs) and on the library's default threads.

Run: ``.venv/bin/python benchmarks/bench_rl.py``. Prints a table, writes ``benchmarks/results/rl.json``.
Target: one iteration <= 1 s on this CPU.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from visuomotor.rl.controller import LinearGaussianController
from visuomotor.rl.costs import ActionCost, DistanceCost, SumCost, quadratic_approximation
from visuomotor.rl.dynamics import fit_dynamics
from visuomotor.rl.learner import LearnerConfig, new_condition_state, one_blas_thread, update_condition
from visuomotor.rl.lqr import backward_pass

RESULTS = Path(__file__).parent / "results"
T, DX, DU, N = 100, 40, 7, 5


def _samples(rng: np.random.Generator, ctrl: LinearGaussianController) -> tuple[np.ndarray, np.ndarray]:
    """Rollouts of a stable random linear system with a mild nonlinearity (so the GMM has structure)."""
    A = np.eye(DX) * 0.95 + 0.02 * rng.standard_normal((DX, DX))
    B = 0.1 * rng.standard_normal((DX, DU))
    X, U = np.zeros((N, T, DX)), np.zeros((N, T, DU))
    X[:, 0] = rng.standard_normal((N, DX)) * 0.1
    for i in range(N):
        for t in range(T):
            U[i, t] = ctrl.act(t, X[i, t], rng.standard_normal(DU))
            if t < T - 1:
                X[i, t + 1] = A @ X[i, t] + B @ U[i, t] + 0.05 * np.tanh(X[i, t]) + 0.01 * rng.standard_normal(DX)
    return X, U


def _iterations(threads: str) -> tuple[list[float], list[float], LearnerConfig, object]:
    """Five timed learner iterations (and plain backward passes) after filling the prior's buffer, with
    NumPy's BLAS on one thread (``"one"``: what ``visuomotor rl`` runs, ``one_blas_thread``) or on the
    library's default (``"default"``)."""
    rng = np.random.default_rng(0)
    ctrl = LinearGaussianController(np.zeros((T, DU, DX)), np.zeros((T, DU)), np.repeat(np.eye(DU)[None], T, 0))
    cost = SumCost([DistanceCost(np.eye(DX)[:6], np.ones(6) * 0.5, l1=1.0, alpha=1e-4), ActionCost(1e-2)])
    config = LearnerConfig()
    state = new_condition_state(ctrl, config)
    iteration, backward = [], []
    with one_blas_thread() if threads == "one" else contextlib.nullcontext():
        # Fill the prior's buffer (20 samples) first, as after four iterations of a real run.
        for _ in range(4):
            update_condition(state, *_samples(rng, state.controller), cost, config, rng)
        for _ in range(5):
            X, U = _samples(rng, state.controller)
            t0 = time.perf_counter()
            update_condition(state, X, U, cost, config, rng)
            iteration.append(time.perf_counter() - t0)
            dyn = fit_dynamics(X, U, state.prior)
            quad = quadratic_approximation(cost, X, U)
            t0 = time.perf_counter()
            backward_pass(quad, dyn)
            backward.append(time.perf_counter() - t0)
    return iteration, backward, config, state


def main() -> dict:
    runs = {threads: _iterations(threads) for threads in ("one", "default", "one")}  # the first warms up
    iteration, backward, config, state = runs["one"]
    it_med, bw_med = statistics.median(iteration), statistics.median(backward)
    default_med = statistics.median(runs["default"][0])
    doc = {
        "shape": {"T": T, "state_dim": DX, "action_dim": DU, "samples": N, "prior_samples": config.prior_max_samples},
        "iteration_s_median": it_med,
        "iteration_s_all": iteration,
        "iteration_default_blas_threads_s_median": default_med,
        "default_blas_threads": os.cpu_count(),
        "backward_pass_s_median": bw_med,
        "iteration_over_backward_pass": it_med / bw_med,
        "dual_iterations_last": state.history[-1],
        "target_s": 1.0,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "rl.json").write_text(json.dumps(doc, indent=2))
    print(f"{'what':<52}{'median':>12}")
    print(f"{'learner iteration, one BLAS thread (as rl runs it)':<52}{it_med * 1e3:>10.0f} ms")
    print(f"{'learner iteration, default BLAS threads':<52}{default_med * 1e3:>10.0f} ms")
    print(f"{'one LQR backward pass (baseline)':<52}{bw_med * 1e3:>10.1f} ms")
    print(f"{'ratio iteration / backward pass':<52}{it_med / bw_med:>12.1f}")
    print(f"target: iteration <= 1 s -> {'met' if it_med <= 1.0 else 'NOT met'}")
    return doc


if __name__ == "__main__":
    main()
