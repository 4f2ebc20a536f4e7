"""The RL artifacts on disk: the controllers (a checkpoint folder like every learned artifact's) and the
samples a later stage starts from."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from visuomotor.rl.controller import LinearGaussianController
from visuomotor.rl.learner import ConditionState
from visuomotor.training.checkpoint import CheckpointError, load_tensors, read_checkpoint_config, save_checkpoint


def save_controllers(folder: str | Path, controllers: Sequence[LinearGaussianController]) -> None:
    """A checkpoint folder (``config.json`` + ``model.safetensors``, :func:`save_checkpoint`) holding each
    condition's ``K``, ``k`` and ``cov`` in float64, bit for bit."""
    import torch

    tensors = {}
    for i, c in enumerate(controllers):
        tensors.update({f"c{i}.{n}": torch.from_numpy(np.ascontiguousarray(getattr(c, n))) for n in ("K", "k", "cov")})
    shape = {"count": len(controllers), "T": controllers[0].T, "du": controllers[0].du, "dx": controllers[0].K.shape[2]}
    save_checkpoint(folder, "controllers", "linear_gaussian", shape, tensors)


def save_samples(path: Path, states: list[ConditionState]) -> None:
    """The trajectories each condition's dynamics prior holds at the end of a stage (its last
    ``learner.prior_max_samples`` rollouts, ``X [N, T, dx]``, ``U [N, T, du]``), for a later stage to
    start from (:func:`load_samples`; GPS's first S-step and prior)."""
    from safetensors.numpy import save_file

    tensors = {}
    for i, st in enumerate(states):
        if st.prior.X is not None and st.prior.U is not None:
            tensors.update({f"c{i}.X": np.ascontiguousarray(st.prior.X), f"c{i}.U": np.ascontiguousarray(st.prior.U)})
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(path)


def load_samples(path: str | Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per condition ``(X, U)`` as :func:`save_samples` wrote them."""
    from safetensors.numpy import load_file

    t = load_file(str(path))
    n = len({k.split(".")[0] for k in t})
    return [(t[f"c{i}.X"], t[f"c{i}.U"]) for i in range(n)]


def load_controllers(folder: str | Path) -> list[LinearGaussianController]:
    """The controllers :func:`save_controllers` wrote. A run folder from before the checkpoint folders
    (``controllers.safetensors`` beside where the folder goes) is converted on first read."""
    folder = Path(folder)
    legacy = folder.with_suffix(".safetensors")
    if not folder.is_dir() and legacy.is_file():
        from safetensors.numpy import load_file

        t = load_file(str(legacy))
        n = len({k.split(".")[0] for k in t})
        save_controllers(
            folder, [LinearGaussianController(t[f"c{i}.K"], t[f"c{i}.k"], t[f"c{i}.cov"]) for i in range(n)]
        )
    doc = read_checkpoint_config(folder, "controllers")
    t = {k: v.numpy() for k, v in load_tensors(folder / "model.safetensors").items()}
    try:
        return [
            LinearGaussianController(t[f"c{i}.K"], t[f"c{i}.k"], t[f"c{i}.cov"])
            for i in range(int(doc["config"]["count"]))
        ]
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(
            f"{folder}: the weights do not hold the controllers config.json describes ({exc})"
        ) from exc
