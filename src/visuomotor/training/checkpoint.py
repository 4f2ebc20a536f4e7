"""Checkpoint folders: ``config.json`` + ``model.safetensors`` (+ extra JSON files). Nothing is pickled.

Every file is written to a temporary name and moved into place with ``os.replace``, so a killed process
never leaves a half-written file. Loading checks the format version and the model kind and names the
folder in every error.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from visuomotor import jsonfile
from visuomotor.configs import check_fields
from visuomotor.data.files import fsync_file, process_running

CHECKPOINT_VERSION = 1
T = TypeVar("T")
M = TypeVar("M", bound=torch.nn.Module)


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded; the message says which folder and what to do."""


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def replace_folder(new: str | os.PathLike, folder: str | os.PathLike) -> None:
    """Put the finished folder ``new`` (on ``folder``'s file system) in ``folder``'s place by two renames:
    ``folder`` is never half written or half deleted; a process killed between them leaves the old one
    as ``folder.old``, which the next call removes."""
    new, folder = Path(new), Path(folder)
    old = folder.with_name(folder.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if folder.exists():
        os.replace(folder, old)
    os.replace(new, folder)
    shutil.rmtree(old, ignore_errors=True)


def replace_folder_with_copy(src: str | os.PathLike, folder: str | os.PathLike) -> None:
    """Put a copy of the finished folder ``src`` in ``folder``'s place (:func:`replace_folder`), ``src`` kept."""
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    replace_folder(tmp, folder)


def file_sha256(path: str | os.PathLike) -> str:
    """The content hash of a file (a data file's or a checkpoint's fingerprint)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_tensors(
    path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None
) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    except Exception as exc:  # safetensors reports a full disk or a write error as its own SafetensorError
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise OSError(exc.errno, f"{path}: cannot write the weights ({exc.strerror or exc})") from exc
        raise OSError(f"{path}: cannot write the weights ({exc}); is the disk full?") from exc
    os.replace(tmp, path)


def load_tensors(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing; the checkpoint folder is incomplete")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from exc


#: Where a save puts the new files before they replace the folder's: ``.staged.<pid>`` (:func:`save_checkpoint`).
STAGED = ".staged"


def save_checkpoint(
    folder: str | os.PathLike,
    kind: str,
    model: str,
    config: dict[str, Any],
    tensors: dict[str, torch.Tensor],
    extra: dict[str, Any] | None = None,
    files: dict[str, bytes] | None = None,
) -> Path:
    """Write ``folder/model.safetensors``, ``folder/config.json`` (``{"format_version", "kind", "model",
    "config", "weights_sha256", ...extra}``) and ``files`` (relative path -> content), replacing what the
    folder held as one change.

    Everything is first written to ``folder/.staged.<pid>/``; moving the weights into place is the commit
    point, after which the rest follows (``config.json`` last). A save killed before the commit leaves the
    old checkpoint whole; one killed after it is completed by the next :func:`read_checkpoint_config`.
    """
    folder = Path(folder)
    staged = folder / f"{STAGED}.{os.getpid()}"
    if staged.exists():
        shutil.rmtree(staged)
    staged.mkdir(parents=True)
    try:
        save_tensors(staged / "model.safetensors", tensors)
        for rel, content in (files or {}).items():
            (staged / rel).parent.mkdir(parents=True, exist_ok=True)
            (staged / rel).write_bytes(content)
        doc = {
            "format_version": CHECKPOINT_VERSION,
            "kind": kind,
            "model": model,
            "config": config,
            "weights_sha256": file_sha256(staged / "model.safetensors"),
            **(extra or {}),
        }
        (staged / "config.json").write_text(json.dumps(doc, indent=2) + "\n")
        for path in staged.rglob("*"):
            if path.is_file():
                fsync_file(path)
    except BaseException as exc:  # before the commit point: the old checkpoint stays, nothing half-written
        shutil.rmtree(staged, ignore_errors=True)
        if isinstance(exc, OSError):
            raise OSError(exc.errno, f"{folder}: the checkpoint could not be written ({exc.strerror or exc})") from exc
        raise
    os.replace(staged / "model.safetensors", folder / "model.safetensors")  # the commit point
    _complete_staged(folder, staged)
    return folder


def _complete_staged(folder: Path, staged: Path) -> None:
    """Finish a save whose weights are in place (move the staged files in, ``config.json`` last), or drop
    one that never reached its commit point and whose process is gone (or is this one: a save runs to its
    end before anything here reads)."""
    staged_config = staged / "config.json"
    committed = False
    if staged_config.is_file() and (folder / "model.safetensors").is_file():
        try:
            expected = json.loads(staged_config.read_text()).get("weights_sha256")
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            expected = None
        committed = expected is not None and file_sha256(folder / "model.safetensors") == expected
    if committed:
        rest = sorted(p for p in staged.rglob("*") if p.is_file() and p != staged_config)
        for path in [*rest, staged_config]:
            target = folder / path.relative_to(staged)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
    elif (pid := staged.name.rpartition(".")[2]).isdigit() and int(pid) != os.getpid() and process_running(int(pid)):
        return  # another process's save in progress: not ours to drop
    shutil.rmtree(staged, ignore_errors=True)


def read_checkpoint_config(folder: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Read and check ``folder/config.json`` for a checkpoint of ``kind`` (e.g. ``"encoder"``)."""
    folder = Path(folder)
    for staged in sorted(folder.glob(f"{STAGED}.*")):
        with contextlib.suppress(OSError):  # a read-only folder: the check below still refuses a mixed pair
            _complete_staged(folder, staged)
    cfg_path = folder / "config.json"
    if not cfg_path.is_file():
        raise CheckpointError(f"{folder}: no config.json; not a visuomotor checkpoint folder")
    try:
        doc = jsonfile.read(cfg_path)
    except ValueError as exc:
        raise CheckpointError(str(exc)) from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("config"), dict):
        raise CheckpointError(f"{cfg_path}: not a checkpoint configuration (a JSON object with a 'config' object)")
    version = doc.get("format_version")
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{folder}: checkpoint format version {version}, this visuomotor reads {CHECKPOINT_VERSION}; "
            "retrain it or use the release that wrote it"
        )
    if doc.get("kind") != kind:
        raise CheckpointError(f"{folder}: a checkpoint of a {doc.get('kind')!r}, not of an {kind!r}")
    expected = doc.get("weights_sha256")  # folders written before it hold none
    weights = folder / "model.safetensors"
    if expected is not None and weights.is_file() and file_sha256(weights) != expected:
        raise CheckpointError(
            f"{folder}: model.safetensors is not the file config.json was saved with (a save was interrupted "
            "or a file was replaced); retrain, or restore the folder"
        )
    return doc


def retire_fields(config: dict[str, Any], retired: dict[str, Any], where: str) -> dict[str, Any]:
    """``config`` without the fields of options that were removed (``retired``: name -> its off value).

    A checkpoint written before the removal stores them at their off value and loads as before; one
    trained with such an option on is refused, since this version cannot reproduce it."""
    on = {k: config[k] for k in retired if k in config and config[k] != retired[k]}
    if on:
        raise CheckpointError(
            f"{where}: trained with {on}, options this visuomotor no longer has; commit f1b886c, the last with "
            "them, reads it"
        )
    return {k: v for k, v in config.items() if k not in retired}


def typed_config(cls: Callable[..., T], config: Any, where: str) -> T:
    """``cls(**config)`` from a checkpoint's stored configuration, every fault a :class:`CheckpointError`
    naming ``where``: not an object, unknown fields, missing required fields, wrong types or values."""
    try:
        check_fields(cls, config, where)  # type: ignore[arg-type]
        return cls(**config)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: bad configuration ({exc})") from exc


def build_and_load(build: Callable[[], M], path: str | os.PathLike) -> M:
    """The module ``build()`` makes, with the weights of ``path``, checked before any allocation.

    The module is first built on PyTorch's ``meta`` device (shapes, no memory) and its tensor names and
    shapes compared with the safetensors header, so a configuration that disagrees with its weights (say
    a hidden size of 8,000 beside weights for 64) is an error before gigabytes are allocated.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing; the checkpoint folder is incomplete")
    try:
        with safe_open(str(path), framework="pt") as f:
            stored = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118 (not a dict)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from exc
    with torch.device("meta"):
        shape_only = build()
    check_shapes({k: tuple(v.shape) for k, v in shape_only.state_dict().items()}, stored, str(path))
    module = build()
    load_state_into(module, load_tensors(path), str(path))
    return module


def check_shapes(own: dict[str, tuple[int, ...]], stored: dict[str, tuple[int, ...]], where: str) -> None:
    """Raise :class:`CheckpointError` naming missing, unexpected and mis-shaped tensors."""
    missing = sorted(set(own) - set(stored))
    unexpected = sorted(set(stored) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: tensors missing {missing[:8]}, unexpected {unexpected[:8]}; "
            "the checkpoint is for another model or configuration"
        )
    shapes = [k for k in own if own[k] != stored[k]]
    if shapes:
        k = shapes[0]
        raise CheckpointError(
            f"{where}: tensor {k!r} has shape {stored[k]}, the model expects {own[k]}; "
            "config.json and the weights disagree (the checkpoint is for another configuration)"
        )


def load_state_into(module: torch.nn.Module, tensors: dict[str, torch.Tensor], where: str) -> None:
    """Load ``tensors`` into ``module`` strictly, naming missing, unexpected and mis-shaped tensors."""
    check_shapes(
        {k: tuple(v.shape) for k, v in module.state_dict().items()},
        {k: tuple(v.shape) for k, v in tensors.items()},
        where,
    )
    module.load_state_dict(tensors, strict=True)


def optimizer_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Flatten an optimizer state into tensors + JSON (param groups and scalar entries)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for idx, state in sd["state"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{idx}.{key}"] = value
            else:
                scalars[f"{idx}.{key}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_tensors(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, value in list(tensors.items()) + list(meta["scalars"].items()):
        idx, key = name.split(".", 1)
        state.setdefault(int(idx), {})[key] = value
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
