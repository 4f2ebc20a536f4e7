"""Episodes on disk: HDF5, format version 1, with robomimic's key names and attributes.

Layout::

    /data                      attrs: format_version, env_id, env_kwargs (JSON), fps, total,
                               env_args (JSON, robomimic-style), task_graph (JSON; compound tasks only)
    /data/demo_<i>             attrs: num_samples, seed, reset_options (JSON)
    /data/demo_<i>/obs/image   uint8   [T, H, W, 3]  chunked per frame, gzip
    /data/demo_<i>/obs/joints  float32 [T, J]
    /data/demo_<i>/actions     float32 [T, A]
    /data/demo_<i>/states      float64 [T, S]
    /data/demo_<i>/units       compound [U]: name, from_state, to_state, t_start, t_end (exclusive)

Row ``t`` holds the observation before command ``t``. The last row of an episode is the observation
after its final command, with ``actions`` repeating that command (the robot holds still).

Writing is crash-safe: the file on disk is only ever replaced whole (write to a temporary copy, flush,
``os.replace``), so a killed collection leaves a readable file holding every finished demo.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from visuomotor import jsonfile
from visuomotor.data.files import fsync_file, process_running
from visuomotor.envs.task_graph import TaskGraph, UnitSegment

FORMAT_VERSION = 1
#: Largest seed a run takes: every episode's seed (``seed + i``) is stored as an HDF5 integer attribute.
MAX_SEED = 2**32 - 1
#: Largest magnitude accepted in joints, actions and states: no robot reads a million in any unit, so a
#: larger value is corrupt bytes (a finite float32 reaches 3.4e38).
MAX_ABS_VALUE = 1e6
#: On-disk dtype and rank of each per-step dataset of a demo.
DEMO_ARRAYS = {
    "obs/image": ("uint8", 4),
    "obs/joints": ("float32", 2),
    "actions": ("float32", 2),
    "states": ("float64", 2),
}
UNIT_DTYPE = np.dtype(
    [("name", "S32"), ("from_state", "S32"), ("to_state", "S32"), ("t_start", "<i8"), ("t_end", "<i8")]
)


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message names the file, the demo and what is wrong."""

    def __init__(self, path: str | os.PathLike, message: str, demo: str | None = None) -> None:
        self.path = str(path)
        self.demo = demo
        where = f"{self.path}" + (f" [{demo}]" if demo else "")
        super().__init__(f"{where}: {message}")


@dataclass
class Episode:
    """One demonstration in memory. ``T`` rows; shapes as in the module docstring."""

    images: np.ndarray
    joints: np.ndarray
    actions: np.ndarray
    states: np.ndarray
    seed: int = 0
    reset_options: dict[str, Any] = field(default_factory=dict)
    units: list[UnitSegment] | None = None

    @property
    def num_samples(self) -> int:
        return int(self.images.shape[0])

    def validate(self, where: str = "episode", graph: TaskGraph | None = None) -> None:
        """Check shapes, finite values and unit labels; raise ``ValueError`` naming the first problem.

        Units must tile the episode (the first starts at 0, each where the previous ends, the last ends
        at ``T``), chain (``to_state`` of one is ``from_state`` of the next) and, given ``graph``, be
        units of it with its states.
        """
        t = self.num_samples
        if self.images.ndim != 4 or self.images.shape[-1] != 3 or self.images.dtype != np.uint8:
            raise ValueError(f"{where}: images must be uint8 [T, H, W, 3], got {self.images.dtype} {self.images.shape}")
        for name, arr in (("joints", self.joints), ("actions", self.actions), ("states", self.states)):
            if arr.ndim != 2 or arr.shape[0] != t:
                raise ValueError(f"{where}: {name} must be [T={t}, D], got {arr.shape}")
            check_values(arr, f"{where}: {name}")
        if t < 1:
            raise ValueError(f"{where}: an episode needs at least one step")
        if self.units is not None:
            check_units(self.units, t, where, graph)


def check_values(arr: np.ndarray, where: str) -> None:
    """Raise ``ValueError`` unless ``arr`` is a float array of finite values within +-``MAX_ABS_VALUE``."""
    if arr.dtype.kind != "f":
        raise ValueError(f"{where} must be floating point, got {arr.dtype}")
    if arr.size == 0:
        return
    bad = ~np.isfinite(arr) | (np.abs(arr) > MAX_ABS_VALUE)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{where}[{row}, {col}] = {float(arr[row, col])!r}: values must be finite and within +-{MAX_ABS_VALUE:g} "
            "(corrupt bytes or a unit mix-up?)"
        )


def check_units(units: list[UnitSegment], t: int, where: str, graph: TaskGraph | None = None) -> None:
    """Units tile ``[0, t)`` in order, chain state to state and, given ``graph``, follow it (from its start
    state, each unit one of its units)."""
    if not units:
        raise ValueError(f"{where}: an empty unit list; label the episode or store no units")
    if graph is not None and units[0].from_state != graph.start_state:
        raise ValueError(
            f"{where}: unit 0 ({units[0].name!r}) starts in {units[0].from_state!r}, but an episode of task graph "
            f"{graph.name!r} starts in {graph.start_state!r}"
        )
    expected_start = 0
    for i, u in enumerate(units):
        if u.t_start != expected_start or not u.t_start < u.t_end <= t:
            raise ValueError(
                f"{where}: unit {i} ({u.name!r}) spans [{u.t_start}, {u.t_end}); units must tile the episode "
                f"[0, {t}) in order, so it must start at {expected_start} and end after it, at {t} at most"
            )
        if i and u.from_state != units[i - 1].to_state:
            raise ValueError(
                f"{where}: unit {i} ({u.name!r}) starts in {u.from_state!r} but unit {i - 1} "
                f"({units[i - 1].name!r}) ended in {units[i - 1].to_state!r}"
            )
        if graph is not None:
            if u.name not in graph.unit_names:
                raise ValueError(
                    f"{where}: unit {i} ({u.name!r}) is not a unit of task graph {graph.name!r}: "
                    f"{list(graph.unit_names)}"
                )
            g = graph.unit(u.name)
            if (u.from_state, u.to_state) != (g.from_state, g.to_state):
                raise ValueError(
                    f"{where}: unit {i} ({u.name!r}) goes {u.from_state} -> {u.to_state}, the task graph "
                    f"says {g.from_state} -> {g.to_state}"
                )
        expected_start = u.t_end
    if expected_start != t:
        raise ValueError(f"{where}: the last unit ends at {expected_start}, the episode at {t}: units must tile it")


def _units_array(units: list[UnitSegment]) -> np.ndarray:
    rows = []
    for u in units:
        for s in (u.name, u.from_state, u.to_state):
            if len(s.encode()) > 32:
                raise ValueError(f"unit or state name {s!r} is longer than 32 bytes")
        rows.append((u.name.encode(), u.from_state.encode(), u.to_state.encode(), u.t_start, u.t_end))
    return np.array(rows, dtype=UNIT_DTYPE)


class EpisodeWriter:
    """Appends demos to an HDF5 file, each one whole or not at all.

    Each :meth:`append` copies the file, adds the demo to the copy, flushes it and atomically replaces
    the original, so a process killed at any moment leaves the last complete file. The copy makes the
    cost of writing grow with the file size; at the default dataset size (~100 demos) it is ~1 s in all.

    With ``overwrite`` over an existing file, the demos go to a working copy beside it and replace the
    old file only at :meth:`close`: a run that fails or is killed before then leaves the old file whole
    (:meth:`abort`, or leaving a ``with`` block by an exception, discards the new demos). Temporary files
    of killed writers (``.NAME.<pid>[.new].tmp`` of a process no longer running) are removed on creation.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        env_id: str,
        env_kwargs: dict[str, Any],
        fps: float,
        task_graph: TaskGraph | None = None,
        overwrite: bool = False,
        attrs: dict[str, Any] | None = None,
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists; pass overwrite=True (--overwrite) or choose another --out")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(self.path)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        # Where the demos go: the file itself, or (replacing an existing one) a working copy until close().
        self._work: Path | None = self.path
        if self.path.exists():
            self._work = self.path.with_name(f".{self.path.name}.{os.getpid()}.new.tmp")
        self.task_graph = task_graph
        self.count = 0
        self.total = 0
        env_args = {"env_name": env_id, "type": 2, "env_kwargs": env_kwargs}
        with h5py.File(self._tmp, "w") as f:
            g = f.create_group("data")
            g.attrs["format_version"] = FORMAT_VERSION
            g.attrs["env_id"] = env_id
            g.attrs["env_kwargs"] = json.dumps(env_kwargs, sort_keys=True)
            g.attrs["env_args"] = json.dumps(env_args, sort_keys=True)
            g.attrs["fps"] = float(fps)
            g.attrs["total"] = 0
            if task_graph is not None:
                g.attrs["task_graph"] = task_graph.to_json()
            for key, value in (attrs or {}).items():
                g.attrs[key] = json.dumps(value, sort_keys=True)  # extra metadata, JSON like the rest
        self._publish()

    def append(self, episode: Episode) -> str:
        """Write ``episode`` as the next ``demo_<i>``; return its key."""
        if self._work is None:
            raise ValueError(f"{self.path}: the writer was closed")
        key = f"demo_{self.count}"
        episode.validate(f"{self.path} [{key}]", self.task_graph)
        shutil.copyfile(self._work, self._tmp)
        try:
            with h5py.File(self._tmp, "a") as f:
                g = f["data"].create_group(key)
                t = episode.num_samples
                g.attrs["num_samples"] = t
                g.attrs["seed"] = int(episode.seed)
                g.attrs["reset_options"] = json.dumps(episode.reset_options, sort_keys=True)
                obs = g.create_group("obs")
                h, w = episode.images.shape[1:3]
                # fletcher32: a checksum per chunk, so corrupted bytes are an error on read, never data.
                obs.create_dataset(
                    "image",
                    data=episode.images,
                    chunks=(1, h, w, 3),
                    compression="gzip",
                    compression_opts=4,
                    fletcher32=True,
                )
                obs.create_dataset("joints", data=episode.joints.astype(np.float32), fletcher32=True)
                g.create_dataset("actions", data=episode.actions.astype(np.float32), fletcher32=True)
                g.create_dataset("states", data=episode.states.astype(np.float64), fletcher32=True)
                if episode.units is not None:
                    g.create_dataset("units", data=_units_array(episode.units), fletcher32=True)
                f["data"].attrs["total"] = int(f["data"].attrs["total"]) + t
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        self._publish()
        self.count += 1
        self.total += episode.num_samples
        return key

    def _publish(self) -> None:
        assert self._work is not None
        fsync_file(self._tmp)
        os.replace(self._tmp, self._work)

    def close(self) -> None:
        """Finish the file: a working copy (``overwrite``) now replaces the old file."""
        if self._work is not None and self._work != self.path:
            fsync_file(self._work)
            os.replace(self._work, self.path)
        self._work = None
        self._tmp.unlink(missing_ok=True)

    def abort(self) -> None:
        """Stop without finishing: the demos written since an ``overwrite`` are dropped, the old file kept."""
        if self._work is not None and self._work != self.path:
            self._work.unlink(missing_ok=True)
        self._work = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove ``.NAME.<pid>*.tmp`` beside ``path`` left by writers that are no longer running."""
    path = Path(path)
    removed = []
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        pid_text = tmp.name[len(path.name) + 2 :].split(".", 1)[0]
        if not pid_text.isdigit() or int(pid_text) == os.getpid() or process_running(int(pid_text)):
            continue
        tmp.unlink(missing_ok=True)
        removed.append(tmp)
    return removed


def _json_object(text: Any) -> dict[str, Any]:
    value = jsonfile.loads(text, "the attribute")
    if not isinstance(value, dict):
        raise ValueError(f"a JSON object, got {type(value).__name__}")
    return value


def _count(value: Any) -> int:
    n = int(value)
    if n != value or n < 0:
        raise ValueError(f"a count >= 0, got {value!r}")
    return n


def _positive(value: Any) -> float:
    x = float(value)
    if not 0 < x < math.inf:
        raise ValueError(f"a positive number, got {value!r}")
    return x


def _read_units(ds: h5py.Dataset) -> list[UnitSegment]:
    rows = ds[()]
    if rows.dtype != UNIT_DTYPE:
        raise ValueError(f"units must be the compound {UNIT_DTYPE.descr}, got {rows.dtype}")
    return [
        UnitSegment(
            r["name"].decode(), r["from_state"].decode(), r["to_state"].decode(), int(r["t_start"]), int(r["t_end"])
        )
        for r in rows
    ]


def _check_storage(ds: h5py.Dataset) -> None:
    """A declared size must be backed by data in the file: every chunk allocated (a chunked dataset) or
    the whole array stored (a contiguous one), so a forged shape is an error, not a huge allocation."""
    if ds.size == 0:
        return
    if ds.chunks is not None:
        expected = math.prod(-(-n // c) for n, c in zip(ds.shape, ds.chunks, strict=True))
        stored = ds.id.get_num_chunks()
        if stored != expected:
            raise ValueError(f"{ds.name}: {ds.shape} declared but only {stored} of its {expected} chunks are stored")
    elif ds.id.get_storage_size() < ds.nbytes:
        raise ValueError(
            f"{ds.name}: {ds.shape} declared but only {ds.id.get_storage_size()} of {ds.nbytes} bytes stored"
        )


_DEMO_NAME = re.compile(r"demo_(0|[1-9][0-9]*)")


def _demo_index(key: str) -> int:
    """``demo_<i>``'s i; -1 for any other spelling (``demo_1_0`` is not demo 10, ``demo_01`` not demo 1)."""
    match = _DEMO_NAME.fullmatch(key)
    return int(match.group(1)) if match else -1


def _version(value: Any) -> int:
    """A format version: an integer stored as one (not ``True``, ``1.9`` or the text ``"1"``)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"a whole number stored as an integer, got {value!r} ({type(value).__name__})")
    return int(value)


def _links_inside(path: Path, group: h5py.Group, where: str) -> None:
    """Refuse what would read data from outside the file, past its checksums and fingerprint: external
    and soft links, datasets with external storage, virtual datasets."""
    for name in group:
        link = group.get(name, getlink=True)
        if isinstance(link, (h5py.ExternalLink, h5py.SoftLink)):
            kind = "an external link" if isinstance(link, h5py.ExternalLink) else "a soft link"
            raise DatasetError(path, f"{where}/{name} is {kind}: an episode file holds its own data", where)
        item = group[name]
        if isinstance(item, h5py.Group):
            _links_inside(path, item, f"{where}/{name}")
        elif isinstance(item, h5py.Dataset) and (item.external or item.is_virtual):
            raise DatasetError(path, f"{where}/{name} stores its data outside the file", where)


class EpisodeDataset:
    """Read access to an episode file, checked on open; every error names the file and the demo.

    ``len(ds)``, ``ds.keys``, ``ds.load(key_or_index)``, iteration over loaded :class:`Episode` s.
    Metadata: ``env_id``, ``env_kwargs``, ``fps``, ``total``, ``task_graph``.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(self.path, "no such file; record one with `visuomotor collect --out FILE.h5`")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise DatasetError(self.path, f"not a readable HDF5 file (corrupt or truncated?): {exc}") from exc
        try:
            self._check_header()
        except BaseException:
            self._file.close()
            raise

    def _check_header(self) -> None:
        f = self._file
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise DatasetError(self.path, "no /data group: not a visuomotor episode file")
        attrs = f["data"].attrs
        if attrs.get("format_version") is None:
            raise DatasetError(self.path, "no format_version attribute on /data: not a visuomotor episode file")
        version = self._attr(attrs, "format_version", _version)
        if version != FORMAT_VERSION:
            raise DatasetError(
                self.path,
                f"format version {version}, this visuomotor reads version {FORMAT_VERSION}; "
                "re-record it with `visuomotor collect` or use the visuomotor release that wrote it",
            )
        self.env_id = self._attr(attrs, "env_id", str)
        self.env_kwargs = self._attr(attrs, "env_kwargs", _json_object)
        self.fps = self._attr(attrs, "fps", _positive)
        self.total = self._attr(attrs, "total", int)
        self.collect_config: dict[str, Any] | None = (
            self._attr(attrs, "collect_config", _json_object) if "collect_config" in attrs else None
        )
        self.task_graph: TaskGraph | None = (
            self._attr(attrs, "task_graph", TaskGraph.from_json) if "task_graph" in attrs else None
        )
        keys = [k for k in f["data"] if k.startswith("demo_")]
        bad = [k for k in keys if _demo_index(k) < 0]
        if bad:
            raise DatasetError(self.path, f"demo groups with malformed names: {bad}")
        self.keys: list[str] = sorted(keys, key=_demo_index)
        seen: dict[Any, str] = {}
        for k in self.keys:
            link = f["data"].get(k, getlink=True)
            if not isinstance(link, h5py.HardLink):
                raise DatasetError(self.path, "a link, not a demo group: an episode file holds its own data", k)
            if not isinstance(f["data"][k], h5py.Group):
                raise DatasetError(self.path, "a dataset where a demo group belongs", k)
            address = h5py.h5o.get_info(f["data"][k].id).addr
            if address in seen:
                raise DatasetError(self.path, f"the same group as {seen[address]} (a hard link): counted twice", k)
            seen[address] = k
            _links_inside(self.path, f["data"][k], k)
        counted = 0
        for k in self.keys:
            if "num_samples" not in f["data"][k].attrs:
                raise DatasetError(self.path, "no num_samples attribute", k)
            counted += self._attr(f["data"][k].attrs, "num_samples", _count, k)
        if counted != self.total:
            raise DatasetError(self.path, f"/data total={self.total} but the demos hold {counted} samples")
        widths: dict[str, tuple[int, ...]] = {}
        for key in self.keys:
            self._check_demo(key, widths)

    def _attr(
        self, attrs: h5py.AttributeManager, name: str, parse: Callable[[Any], Any], demo: str | None = None
    ) -> Any:
        """Attribute ``name`` parsed by ``parse``; a missing or malformed one is a :class:`DatasetError`."""
        try:
            value = attrs[name]
            return parse(value.decode() if isinstance(value, bytes) else value)
        except (KeyError, TypeError, ValueError, OverflowError, AttributeError) as exc:
            raise DatasetError(self.path, f"missing or malformed attribute {name!r} ({exc})", demo) from exc

    def _check_demo(self, key: str, widths: dict[str, tuple[int, ...]]) -> None:
        """Everything but the image pixels: datasets present with their dtype, rank and row count, the
        same widths as the first demo, storage for every declared row, finite values, unit labels."""
        g = self._file["data"][key]
        t = self._attr(g.attrs, "num_samples", _count, key)
        self._attr(g.attrs, "seed", int, key)
        self._attr(g.attrs, "reset_options", _json_object, key)
        try:
            for name, (dtype, rank) in DEMO_ARRAYS.items():
                ds = g.get(name)
                if not isinstance(ds, h5py.Dataset):
                    raise DatasetError(self.path, f"no dataset {name!r}", key)
                if ds.dtype != np.dtype(dtype) or ds.ndim != rank or ds.shape[0] != t:
                    raise DatasetError(
                        self.path,
                        f"{name} must be {dtype} of rank {rank} with num_samples={t} rows, got {ds.dtype} {ds.shape}",
                        key,
                    )
                if widths.setdefault(name, ds.shape[1:]) != ds.shape[1:]:
                    raise DatasetError(
                        self.path,
                        f"{name} has shape [T, {', '.join(map(str, ds.shape[1:]))}], the first demo "
                        f"[T, {', '.join(map(str, widths[name]))}]: every demo of a file must match",
                        key,
                    )
                _check_storage(ds)
                if name != "obs/image":
                    check_values(ds[()], name)
            if "units" in g:
                check_units(_read_units(g["units"]), t, "units", self.task_graph)
        except DatasetError:
            raise
        except KeyError as exc:
            raise DatasetError(self.path, f"missing dataset or attribute ({exc})", key) from exc
        except OSError as exc:
            raise DatasetError(
                self.path, f"unreadable data: a checksum failed or the file is corrupt ({exc})", key
            ) from exc
        except (ValueError, TypeError) as exc:
            raise DatasetError(self.path, str(exc), key) from exc

    def __len__(self) -> int:
        return len(self.keys)

    def __iter__(self) -> Iterator[Episode]:
        for k in self.keys:
            yield self.load(k)

    def load(self, demo: str | int) -> Episode:
        """Load one demo whole, checking its shapes."""
        key = self.keys[demo] if isinstance(demo, int) else demo
        if key not in self.keys:
            raise DatasetError(self.path, f"no such demo; the file has {len(self.keys)} demos", key)
        g = self._file["data"][key]
        try:
            units = _read_units(g["units"]) if "units" in g else None
            ep = Episode(
                images=g["obs/image"][()],
                joints=g["obs/joints"][()],
                actions=g["actions"][()],
                states=g["states"][()],
                seed=int(g.attrs["seed"]),
                reset_options=_json_object(g.attrs["reset_options"]),
                units=units,
            )
        except KeyError as exc:
            raise DatasetError(self.path, f"missing dataset or attribute ({exc})", key) from exc
        except (OSError, ValueError, TypeError, OverflowError) as exc:
            raise DatasetError(
                self.path, f"unreadable data: a checksum failed or the file is corrupt or truncated ({exc})", key
            ) from exc
        if int(g.attrs["num_samples"]) != ep.num_samples:
            raise DatasetError(
                self.path, f"num_samples={int(g.attrs['num_samples'])} but obs/image has {ep.num_samples} rows", key
            )
        try:
            ep.validate("demo", self.task_graph)
        except ValueError as exc:
            raise DatasetError(self.path, str(exc).removeprefix("demo: "), key) from exc
        return ep

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> EpisodeDataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
