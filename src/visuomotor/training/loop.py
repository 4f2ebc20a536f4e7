"""The one training loop: every model of the project trains through :func:`fit`.

A model is an ``nn.Module`` with ``loss(batch) -> (loss, metrics)``. The loop keeps, in
``run_dir/train_state/``, the last epoch's weights and optimizer state in one safetensors file (atomic),
and the best weights by validation loss. ``resume=True`` continues from the last finished epoch; since
batches depend only on ``(seed, epoch)``, a resumed run ends with the same weights as an uninterrupted
one. A non-finite loss stops training before the step, so no checkpoint is ever overwritten by NaNs.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from safetensors import safe_open
from tqdm import tqdm

from visuomotor.training.checkpoint import (
    CheckpointError,
    load_state_into,
    optimizer_from_tensors,
    optimizer_to_tensors,
    save_tensors,
)


def candidate_seed(seed: int, k: int) -> int:
    """The seed of candidate ``k`` of a run seeded ``seed`` (encoder and policy candidates alike)."""
    return seed + 1000 * k


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """PyTorch's intra-op pool on one thread, its previous size restored on exit (error or not).

    Float sums follow the thread count, so work that must give the same bits on any machine (policy
    training, the demo's evaluation, the RL pipeline's encoder) runs inside this."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass
class TrainConfig:
    """Optimisation settings shared by every model (Adam)."""

    epochs: int = 20
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    seed: int = 0
    #: ``"constant"`` or ``"cosine"`` (per epoch, from ``lr`` down to ``lr_final * lr`` at the last epoch).
    lr_schedule: str = "constant"
    lr_final: float = 0.02
    #: Which weights the model holds on return: ``"best"`` by validation loss, or ``"last"`` (the final
    #: epoch's; the policy uses it, docs/policy.md says why).
    keep: str = "best"
    #: Also save the weights after every ``snapshot_every``-th epoch as
    #: ``train_state/epoch_NNNN.safetensors`` (candidates for a selection after training; 0: none).
    snapshot_every: int = 0
    #: Measure the validation loss every N epochs and at the last (it does not touch the training; with
    #: ``keep="best"`` the best of the epochs measured).
    val_every: int = 1

    def __post_init__(self) -> None:
        if self.val_every < 1:
            raise ValueError(f"TrainConfig.val_every must be >= 1, got {self.val_every}")
        if self.snapshot_every < 0:
            raise ValueError(f"TrainConfig.snapshot_every must be >= 0, got {self.snapshot_every}")
        if self.seed < 0:
            raise ValueError(f"TrainConfig.seed must be >= 0, got {self.seed}")
        if self.keep not in ("best", "last"):
            raise ValueError(f"TrainConfig.keep must be 'best' or 'last', got {self.keep!r}")
        if self.epochs < 1:
            raise ValueError(f"TrainConfig.epochs must be >= 1, got {self.epochs}")
        if not 0 < self.lr < float("inf"):
            raise ValueError(f"TrainConfig.lr must be positive and finite, got {self.lr}")
        if self.grad_clip <= 0:
            raise ValueError(f"TrainConfig.grad_clip must be positive, got {self.grad_clip}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"TrainConfig.lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")

    def lr_at(self, epoch: int) -> float:
        """Learning rate of ``epoch`` (1-based); a pure function of the epoch, so resume needs no state."""
        if self.lr_schedule == "constant" or self.epochs == 1:
            return self.lr
        frac = (epoch - 1) / (self.epochs - 1)
        return self.lr * (self.lr_final + (1.0 - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * frac)))


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN or infinite loss; the last good checkpoint is kept."""


def _without_epochs(run_config: dict[str, Any] | None) -> dict[str, Any] | None:
    """What must match on resume: everything but the epoch count (resuming may train longer), compared
    as JSON sees it (a tuple saved is a list read back)."""
    if run_config is None:
        return None
    return json.loads(json.dumps({k: v for k, v in run_config.items() if k != "epochs"}, sort_keys=True))


def snapshot_path(run_dir: str | Path, epoch: int) -> Path:
    """Where :func:`fit` saves the weights after ``epoch`` (``TrainConfig.snapshot_every``)."""
    return Path(run_dir) / "train_state" / f"epoch_{epoch:04d}.safetensors"


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = rows[0].keys() if rows else []
    return {k: float(sum(r[k] for r in rows) / len(rows)) for k in keys}


class Batches(Protocol):
    """One epoch's batches: counted and iterated (``WindowBatches``, ``SequenceBatches``)."""

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Any]: ...


class Trainable(Protocol):
    """A module with ``loss(batch) -> (loss, metrics)``."""

    def loss(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]: ...


def _loss(model: torch.nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
    trainable: Trainable = model  # type: ignore[assignment]  # nn.Module's attributes are untyped
    return trainable.loss(batch)


def fit(
    model: torch.nn.Module,
    train_batches: Callable[[int], Batches],
    val_batches: Callable[[], Iterable[Any]],
    config: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    desc: str = "train",
    run_config: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Train ``model`` for ``config.epochs`` epochs; return ``{"history", "best_epoch", "best_val"}``.

    ``train_batches(epoch)`` gives that epoch's batches (deterministic in the epoch); ``val_batches()``
    the validation batches. On return the model holds the **best** weights by validation loss (or the
    last epoch's, ``config.keep``).
    ``run_config`` (the full run configuration) must match on resume, except ``epochs``. A folder that
    holds a finished checkpoint (``config.json``, no training state) is replaced only with ``overwrite``.
    """
    run_dir = Path(run_dir)
    state_dir = run_dir / "train_state"
    last_path, best_path = state_dir / "last.safetensors", state_dir / "best.safetensors"
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    state: dict[str, Any] = {
        "epoch": 0,
        "best_val": math.inf,
        "best_epoch": 0,
        "history": [],
        "run_config": run_config,
        "train_config": asdict(config),
    }
    if not last_path.exists() and (run_dir / "config.json").is_file() and not overwrite:
        raise FileExistsError(
            f"{run_dir} holds a finished checkpoint; choose another --out, or pass --overwrite to replace it"
        )
    if last_path.exists() and overwrite and not resume:
        shutil.rmtree(state_dir)  # a new run; the old checkpoint stays until the new one is saved
    if last_path.exists():
        if not resume:
            raise FileExistsError(
                f"{run_dir} holds a training run; pass --resume to continue it, --overwrite to replace it, "
                "or choose another --out"
            )
        state = _load_last(last_path, model, opt)
        saved_data = (state["run_config"] or {}).get("data_sha256")
        if saved_data is not None and saved_data != (run_config or {}).get("data_sha256"):
            raise ValueError(
                f"{run_dir}: --resume on a data file whose content changed since the run began; "
                "restore it, or start a new run in another --out"
            )
        if _without_epochs(state["run_config"]) != _without_epochs(run_config):
            raise ValueError(
                f"{run_dir}: --resume with a different configuration than the run it continues; "
                f"saved: {json.dumps(state['run_config'], sort_keys=True)}"
            )
    run_dir.mkdir(parents=True, exist_ok=True)
    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(run_dir / "tb"), purge_step=state["epoch"] + 1)
    metrics_path = run_dir / "metrics.jsonl"
    start_epoch = state["epoch"] + 1
    if start_epoch == 1:
        metrics_path.unlink(missing_ok=True)
    # Epochs hold (nearly) the same number of batches; building them all up front only to count is waste.
    total_steps = len(train_batches(start_epoch)) * max(0, config.epochs - start_epoch + 1)
    bar = tqdm(total=total_steps, desc=desc, unit="step", disable=not progress)
    try:
        for epoch in range(start_epoch, config.epochs + 1):
            t0 = time.perf_counter()
            model.train()
            for group in opt.param_groups:
                group["lr"] = config.lr_at(epoch)
            rows = []
            for step, batch in enumerate(train_batches(epoch)):
                loss, metrics = _loss(model, batch)
                if not torch.isfinite(loss):
                    raise NonFiniteLossError(
                        f"non-finite training loss ({float(loss.detach())}) at epoch {epoch}, step {step}; "
                        f"the last good checkpoint (epoch {state['epoch']}) is kept in {state_dir}. "
                        "Lower the learning rate or check the data for NaN."
                    )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                opt.step()
                rows.append({"loss": loss.item(), **metrics})
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{rows[-1]['loss']:.4g}")
            train_m = _mean(rows)
            validated = epoch % config.val_every == 0 or epoch == config.epochs
            val_m = evaluate(model, val_batches()) if validated else {}
            row = {
                "epoch": epoch,
                "seconds": time.perf_counter() - t0,
                **{f"train/{k}": v for k, v in train_m.items()},
                **{f"val/{k}": v for k, v in val_m.items()},
            }
            for k, v in row.items():
                if "/" in k:
                    tb.add_scalar(k, v, epoch)
            with metrics_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            state["history"].append(row)
            val_loss = val_m.get("loss", train_m["loss"])
            if validated and val_loss < state["best_val"]:
                state["best_val"], state["best_epoch"] = val_loss, epoch
                save_tensors(best_path, model.state_dict())
            if config.snapshot_every and epoch % config.snapshot_every == 0:
                save_tensors(snapshot_path(run_dir, epoch), model.state_dict())
            state["epoch"] = epoch
            _save_last(last_path, model, opt, state)
            bar.set_postfix(epoch=epoch, train=f"{train_m['loss']:.4g}", val=f"{val_loss:.4g}")
    finally:
        bar.close()
        tb.close()
    if config.keep == "best" and best_path.exists():
        from safetensors.torch import load_file

        load_state_into(model, load_file(str(best_path)), str(best_path))
    return {"history": state["history"], "best_epoch": state["best_epoch"], "best_val": state["best_val"]}


@torch.no_grad()
def evaluate(model: torch.nn.Module, batches: Iterable[Any]) -> dict[str, float]:
    """Mean of ``model.loss`` metrics over ``batches`` in eval mode."""
    model.eval()
    rows = []
    for batch in batches:
        loss, metrics = _loss(model, batch)
        rows.append({"loss": float(loss), **metrics})
    model.train()
    return _mean(rows)


def _save_last(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    opt_tensors, opt_meta = optimizer_to_tensors(opt)
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors.update({f"optim.{k}": v for k, v in opt_tensors.items()})
    meta = {"state": json.dumps({**state, "best_val": float(state["best_val"])}), "optim": json.dumps(opt_meta)}
    save_tensors(path, tensors, metadata=meta)


def _load_last(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer) -> dict[str, Any]:
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata()
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no __iter__
    except Exception as exc:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{path}: unreadable training state ({exc}); delete it to start over") from exc
    model_t = {k.removeprefix("model."): v for k, v in tensors.items() if k.startswith("model.")}
    opt_t = {k.removeprefix("optim."): v for k, v in tensors.items() if k.startswith("optim.")}
    load_state_into(model, model_t, str(path))
    optimizer_from_tensors(opt, opt_t, json.loads(meta["optim"]))
    return json.loads(meta["state"])
