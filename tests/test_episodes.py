import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from visuomotor.data.episodes import FORMAT_VERSION, UNIT_DTYPE, DatasetError, Episode, EpisodeDataset, EpisodeWriter
from visuomotor.envs import COMPOUND_PUSH_GRAPH, ENV_ID
from visuomotor.envs.task_graph import UnitSegment


def _episode(t: int = 5, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        images=rng.integers(0, 255, (t, 8, 8, 3), dtype=np.uint8),
        joints=rng.normal(size=(t, 5)).astype(np.float32),
        actions=rng.normal(size=(t, 5)).astype(np.float32),
        states=rng.normal(size=(t, 12)),
        seed=seed,
        reset_options={"condition": "trained", "position": [0.0, 0.02]},
        units=[UnitSegment("approach", "HOME", "READY", 0, 2), UnitSegment("push", "READY", "READY", 2, t)],
    )


def test_round_trip_is_exact(tmp_path):
    path = tmp_path / "d.h5"
    eps = [_episode(5, 0), _episode(7, 1)]
    with EpisodeWriter(path, ENV_ID, {"image_size": 8}, 10.0, COMPOUND_PUSH_GRAPH) as w:
        for ep in eps:
            w.append(ep)
    with EpisodeDataset(path) as ds:
        assert len(ds) == 2 and ds.total == 12 and ds.fps == 10.0
        assert ds.env_id == ENV_ID and ds.env_kwargs == {"image_size": 8}
        assert ds.task_graph == COMPOUND_PUSH_GRAPH
        for ep, back in zip(eps, ds, strict=True):
            for name in ("images", "joints", "actions", "states"):
                assert np.array_equal(getattr(ep, name), getattr(back, name))
            assert back.units == ep.units and back.seed == ep.seed and back.reset_options == ep.reset_options
    with h5py.File(path, "r") as f:  # robomimic's keys and attributes
        g = f["data"]
        assert g.attrs["format_version"] == FORMAT_VERSION and g.attrs["total"] == 12
        assert json.loads(g.attrs["env_args"])["env_name"] == ENV_ID
        assert g["demo_1"].attrs["num_samples"] == 7
        assert g["demo_0/obs/image"].chunks == (1, 8, 8, 3) and g["demo_0/obs/image"].compression == "gzip"


def test_real_expert_demos_are_labelled_unit_by_unit(small_dataset):
    with EpisodeDataset(small_dataset) as ds:
        names = set()
        for ep in ds:
            assert ep.units[0].t_start == 0 and ep.units[-1].t_end == ep.num_samples
            for a, b in zip(ep.units, ep.units[1:], strict=False):
                assert a.t_end == b.t_start and a.to_state == b.from_state
            names |= {u.name for u in ep.units}
        assert names == set(COMPOUND_PUSH_GRAPH.unit_names)


def test_writer_refuses_to_overwrite(tmp_path):
    path = tmp_path / "d.h5"
    EpisodeWriter(path, ENV_ID, {}, 10.0).close()
    with pytest.raises(FileExistsError, match="--overwrite"):
        EpisodeWriter(path, ENV_ID, {}, 10.0)


def test_bad_episode_is_rejected_before_writing(tmp_path):
    path = tmp_path / "d.h5"
    ep = _episode()
    ep.joints = ep.joints[:-1]
    with EpisodeWriter(path, ENV_ID, {}, 10.0) as w, pytest.raises(ValueError, match="joints must be"):
        w.append(ep)
    with EpisodeDataset(path) as ds:
        assert len(ds) == 0


def test_wrong_version_names_the_file_and_what_to_do(tmp_path):
    path = tmp_path / "d.h5"
    with EpisodeWriter(path, ENV_ID, {}, 10.0) as w:
        w.append(_episode())
    with h5py.File(path, "a") as f:
        f["data"].attrs["format_version"] = 99
    with pytest.raises(DatasetError, match=r"d\.h5: format version 99, this visuomotor reads version 1; re-record"):
        EpisodeDataset(path)


def test_garbage_file_is_a_clear_error(tmp_path):
    path = tmp_path / "junk.h5"
    path.write_bytes(b"not an hdf5 file at all" * 100)
    with pytest.raises(DatasetError, match=r"junk\.h5: not a readable HDF5 file"):
        EpisodeDataset(path)


def test_truncated_file_is_a_clear_error(small_dataset, tmp_path):
    data = small_dataset.read_bytes()
    for keep in (0.5, 0.9):
        path = tmp_path / f"cut{keep}.h5"
        path.write_bytes(data[: int(len(data) * keep)])
        with pytest.raises(DatasetError, match=r"cut0\.\d\.h5"), EpisodeDataset(path) as ds:
            for _ in ds:
                pass


def test_corrupt_demo_names_the_demo(tmp_path):
    path = tmp_path / "d.h5"
    with EpisodeWriter(path, ENV_ID, {}, 10.0) as w:
        w.append(_episode())
        w.append(_episode())
    with h5py.File(path, "a") as f:
        del f["data/demo_1/actions"]
    with pytest.raises(DatasetError, match=r"\[demo_1\]: no dataset 'actions'"):
        EpisodeDataset(path)  # found on open, before any demo is trained on
    with h5py.File(path, "a") as f:
        f["data/demo_0"].attrs["num_samples"] = 3
    with pytest.raises(DatasetError, match="total=10 but the demos hold 8"):
        EpisodeDataset(path)


def test_missing_file_says_how_to_make_one(tmp_path):
    with pytest.raises(DatasetError, match="visuomotor collect"):
        EpisodeDataset(tmp_path / "none.h5")


_WRITER_SCRIPT = """
import sys, numpy as np
sys.path.insert(0, {tests!r})
from test_episodes import _episode
from visuomotor.data.episodes import EpisodeWriter
w = EpisodeWriter({path!r}, "x", {{}}, 10.0)
i = 0
while True:
    w.append(_episode(t=40, seed=i))
    i += 1
    print(i, flush=True)
"""


@pytest.mark.parametrize("delay", [0.3, 0.7, 1.1])
def test_killed_writer_leaves_every_finished_demo(tmp_path, delay):
    path = tmp_path / "killed.h5"
    script = _WRITER_SCRIPT.format(tests=os.path.dirname(__file__), path=str(path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    first = proc.stdout.readline()  # at least one demo is finished
    assert first.strip() == "1"
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    out, _ = proc.communicate()
    finished = int(out.split()[-1]) if out.split() else 1
    with EpisodeDataset(path) as ds:
        # Every demo reported finished is there, whole; at most the one being written is missing.
        assert finished <= len(ds) <= finished + 1
        for i, ep in enumerate(ds):
            assert np.array_equal(ep.images, _episode(t=40, seed=i).images)
    # The killed writer's temporary file (if the kill came mid-append) goes with the next writer.
    EpisodeWriter(tmp_path / "killed.h5", ENV_ID, {}, 10.0, overwrite=True).abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["killed.h5"]


def test_collect_in_worker_processes_writes_the_same_file(tmp_path, monkeypatch):
    from visuomotor.runtime import collect as collect_mod

    monkeypatch.setattr(collect_mod, "CHUNK", 2)  # three jobs for two workers: order across workers
    config = dict(max_pushes=1, demos_per_position=1, recover_share=0.2, overwrite=True)
    one = collect_mod.collect(collect_mod.CollectConfig(out=str(tmp_path / "one.h5"), **config), progress=False)
    two = collect_mod.collect(
        collect_mod.CollectConfig(out=str(tmp_path / "two.h5"), **config), progress=False, workers=2
    )
    assert one["demos"] == two["demos"] == 6 and one["failed"] == two["failed"] == []
    with EpisodeDataset(tmp_path / "one.h5") as a, EpisodeDataset(tmp_path / "two.h5") as b:
        assert len(a) == len(b) == 6
        for x, y in zip(a, b, strict=True):
            for name in ("images", "joints", "actions", "states"):
                assert np.array_equal(getattr(x, name), getattr(y, name)), name
            assert x.units == y.units and x.seed == y.seed and x.reset_options == y.reset_options
    with pytest.raises(ValueError, match="workers"):
        collect_mod.collect(collect_mod.CollectConfig(out=str(tmp_path / "x.h5")), workers=0)


def _children(pid: int) -> list[int]:
    """The live child processes of ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(entry))
    return out


def test_workers_of_a_killed_collect_do_not_outlive_it(tmp_path):
    """``collect --workers 2`` killed with SIGKILL: its worker processes notice and exit (they would
    otherwise finish their jobs and idle as orphans, ~400 MB each)."""
    cmd = [sys.executable, "-m", "visuomotor.cli", "collect", "--out", str(tmp_path / "d.h5"), "--workers", "2"]
    proc = subprocess.Popen([*cmd, "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2:
            time.sleep(0.2)
            workers = [c for c in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
        assert len(workers) == 2, "the workers did not start"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(os.path.exists(f"/proc/{w}") for w in workers):
            time.sleep(0.2)
        alive = [w for w in workers if os.path.exists(f"/proc/{w}")]
        for w in alive:  # leave nothing behind even when the check fails
            os.kill(w, signal.SIGKILL)
        assert not alive, f"workers {alive} outlived their killed parent"
    finally:
        if proc.poll() is None:
            proc.kill()
    # What a kill mid-append leaves (made certain here): the next command cleans it up.
    (tmp_path / f".d.h5.{proc.pid}.tmp").write_bytes(b"half a demo")
    from visuomotor.cli import main

    assert (
        main(
            [
                "collect",
                "--out",
                str(tmp_path / "d.h5"),
                "--overwrite",
                "--max-pushes",
                "1",
                "--demos-per-position",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5"]


def test_overwrite_keeps_the_old_file_until_the_new_one_is_complete(tmp_path):
    path = tmp_path / "d.h5"
    with EpisodeWriter(path, ENV_ID, {}, 10.0, COMPOUND_PUSH_GRAPH) as w:
        w.append(_episode(5, 0))
        w.append(_episode(6, 1))
    with pytest.raises(KeyboardInterrupt), EpisodeWriter(path, ENV_ID, {}, 10.0, overwrite=True) as w:
        w.append(_episode(7, 2))
        with EpisodeDataset(path) as ds:  # the new demo is not in the file yet
            assert [ds.load(i).num_samples for i in range(len(ds))] == [5, 6]
        raise KeyboardInterrupt  # a run stopped half-way
    with EpisodeDataset(path) as ds:
        assert [ds.load(i).num_samples for i in range(len(ds))] == [5, 6]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5"]
    with EpisodeWriter(path, ENV_ID, {}, 10.0, overwrite=True) as w:
        w.append(_episode(7, 2))
    with EpisodeDataset(path) as ds:
        assert len(ds) == 1 and ds.load(0).num_samples == 7
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5"]


def _units(rows: list[tuple[str, str, str, int, int]]) -> np.ndarray:
    return np.array([(n.encode(), a.encode(), b.encode(), s, e) for n, a, b, s, e in rows], dtype=UNIT_DTYPE)


def _replace(group: h5py.Group, name: str, data: np.ndarray) -> None:
    del group[name]
    group.create_dataset(name, data=data)


def _forge_huge_demo(f: h5py.File) -> None:
    """A demo that declares 200,000 frames but stores one (a forged header of ~1 KB)."""
    g = f["data"].create_group("demo_2")
    t = 200_000
    g.attrs.update({"num_samples": t, "seed": 0, "reset_options": "{}"})
    image = g.create_dataset("obs/image", (t, 8, 8, 3), np.uint8, chunks=(1, 8, 8, 3), compression="gzip")
    image[0] = 1
    g.create_dataset("obs/joints", (t, 5), np.float32)
    g.create_dataset("actions", (t, 5), np.float32)
    g.create_dataset("states", (t, 12), np.float64)
    g.create_dataset("units", data=_units([("approach", "HOME", "READY", 0, t)]))
    f["data"].attrs["total"] = int(f["data"].attrs["total"]) + t


MALFORMED = {
    "units with a gap": (
        lambda g: _replace(g, "units", _units([("approach", "HOME", "READY", 0, 2), ("push", "READY", "READY", 3, 5)])),
        r"unit 1 \('push'\) spans \[3, 5\); units must tile",
    ),
    "units not starting at 0": (
        lambda g: _replace(g, "units", _units([("approach", "HOME", "READY", 1, 5)])),
        "must start at 0",
    ),
    "units ending before the episode": (
        lambda g: _replace(g, "units", _units([("approach", "HOME", "READY", 0, 4)])),
        "the last unit ends at 4, the episode at 5",
    ),
    "a unit not in the task graph": (
        lambda g: _replace(g, "units", _units([("fly", "HOME", "READY", 0, 5)])),
        r"\('fly'\) is not a unit of task graph 'compound-push'",
    ),
    "an unknown state name": (
        lambda g: _replace(g, "units", _units([("approach", "HOME", "NOWHERE", 0, 5)])),
        "goes HOME -> NOWHERE, the task graph says HOME -> READY",
    ),
    "states that do not chain": (
        lambda g: _replace(
            g, "units", _units([("approach", "HOME", "READY", 0, 2), ("relocate", "AT_BLOCK", "READY", 2, 5)])
        ),
        r"starts in 'AT_BLOCK' but unit 0 \('approach'\) ended in 'READY'",
    ),
    "int64 joints": (
        lambda g: _replace(g, "obs/joints", np.zeros((5, 5), np.int64)),
        "obs/joints must be float32 of rank 2",
    ),
    "a joint at 1e30": (
        lambda g: g["obs/joints"].__setitem__((2, 1), 1e30),
        r"obs/joints\[2, 1\] = .*within \+-1e\+06",
    ),
    "a NaN action": (
        lambda g: g["actions"].__setitem__((4, 0), np.nan),
        r"actions\[4, 0\] = nan",
    ),
    "6 joints among 5-joint demos": (
        lambda g: _replace(g, "obs/joints", np.zeros((5, 6), np.float32)),
        r"obs/joints has shape \[T, 6\], the first demo \[T, 5\]",
    ),
    "a units table of another dtype": (
        lambda g: _replace(g, "units", np.zeros(2, np.int64)),
        "units must be the compound",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_demos_are_refused_on_open_naming_file_demo_and_field(tmp_path, case):
    path = tmp_path / "d.h5"
    with EpisodeWriter(path, ENV_ID, {}, 10.0, COMPOUND_PUSH_GRAPH) as w:
        w.append(_episode(5, 0))
        w.append(_episode(5, 1))
    mutate, message = MALFORMED[case]
    with h5py.File(path, "a") as f:
        mutate(f["data/demo_1"])
    with pytest.raises(DatasetError, match=message) as err:
        EpisodeDataset(path)
    assert str(err.value).startswith(f"{path} [demo_1]: ")


def test_a_declared_size_without_its_data_is_refused_before_any_allocation(tmp_path):
    path = tmp_path / "d.h5"
    with EpisodeWriter(path, ENV_ID, {}, 10.0, COMPOUND_PUSH_GRAPH) as w:
        w.append(_episode(5, 0))
        w.append(_episode(5, 1))
    with h5py.File(path, "a") as f:
        _forge_huge_demo(f)
    assert path.stat().st_size < 1_000_000  # 200,000 frames of 8x8x3 would be 38 MB
    with pytest.raises(DatasetError, match=r"\[demo_2\]: .*obs/image: \(200000, 8, 8, 3\) declared but only 1 of"):
        EpisodeDataset(path)


def test_corrupted_bytes_fail_their_checksum_instead_of_reading_as_data(tmp_path):
    path = tmp_path / "d.h5"
    with EpisodeWriter(path, ENV_ID, {}, 10.0, COMPOUND_PUSH_GRAPH) as w:
        w.append(_episode(5, 0))
    with h5py.File(path, "r") as f:
        ds = f["data/demo_0/obs/joints"]
        assert ds.fletcher32 and f["data/demo_0/obs/image"].fletcher32
        offset = ds.id.get_chunk_info(0).byte_offset
    with open(path, "r+b") as fh:  # 16 bytes inside the joints: four float32 values
        fh.seek(offset + 8)
        fh.write(np.full(4, np.nan, np.float32).tobytes())
    with pytest.raises(DatasetError, match=r"\[demo_0\]: unreadable data: a checksum failed"):
        EpisodeDataset(path)


def test_the_writer_refuses_units_that_break_the_task_graph(tmp_path):
    path = tmp_path / "d.h5"
    ep = _episode()
    ep.units = [UnitSegment("approach", "HOME", "READY", 0, 2), UnitSegment("finish", "AT_BLOCK", "HOME", 2, 5)]
    with EpisodeWriter(path, ENV_ID, {}, 10.0, COMPOUND_PUSH_GRAPH) as w, pytest.raises(ValueError, match="ended in"):
        w.append(ep)
    with EpisodeDataset(path) as ds:
        assert len(ds) == 0
