"""Input a user gets wrong, as a hostile but realistic user tries it: each is a clear error naming the file
or field (exit 2, nothing partial left behind) or a refusal, never a traceback or a silent acceptance."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from visuomotor.cli import main
from visuomotor.data.episodes import DatasetError, Episode, EpisodeDataset, EpisodeWriter
from visuomotor.envs import COMPOUND_PUSH_GRAPH, ENV_ID
from visuomotor.envs.task_graph import UnitSegment
from visuomotor.policies.runner import load_policy_folder
from visuomotor.training.checkpoint import CheckpointError


def _copy(src: Path, dst: Path) -> Path:
    shutil.copyfile(src, dst)
    return dst


def _demo(t: int, seed: int = 0, joints: np.ndarray | None = None, images: np.ndarray | None = None) -> Episode:
    rng = np.random.default_rng(seed)
    half = max(1, t // 2)
    units = [UnitSegment("approach", "HOME", "READY", 0, half)]
    if t > half:
        units.append(UnitSegment("push", "READY", "READY", half, t))
    return Episode(
        images=rng.integers(0, 255, (t, 64, 64, 3), dtype=np.uint8) if images is None else images,
        joints=np.zeros((t, 5), np.float32) if joints is None else joints,
        actions=np.zeros((t, 5), np.float32),
        states=np.zeros((t, 12)),
        seed=seed,
        units=units,
    )


def _write(path: Path, demos: list[Episode]) -> Path:
    with EpisodeWriter(path, ENV_ID, {"image_size": 64}, 10.0, COMPOUND_PUSH_GRAPH) as w:
        for d in demos:
            w.append(d)
    return path


# -- the episode file ------------------------------------------------------------------------------


def test_a_dataset_where_a_demo_group_belongs_is_a_dataset_error(small_dataset, tmp_path):
    path = _copy(small_dataset, tmp_path / "d.h5")
    with h5py.File(path, "a") as f:
        del f["data/demo_3"]
        f["data/demo_3"] = np.zeros(3)
    with pytest.raises(DatasetError, match=r"demo_3.*a dataset where a demo group belongs"):
        EpisodeDataset(path)


def test_a_demo_linked_twice_or_named_ambiguously_or_kept_outside_the_file_is_refused(small_dataset, tmp_path):
    path = _copy(small_dataset, tmp_path / "d.h5")
    with h5py.File(path, "a") as f:
        f["data/demo_4"] = f["data/demo_0"]  # a hard link: the same demo counted twice
        f["data"].attrs["total"] = int(f["data"].attrs["total"]) + int(f["data/demo_0"].attrs["num_samples"])
    with pytest.raises(DatasetError, match="counted twice"):
        EpisodeDataset(path)

    path = _copy(small_dataset, tmp_path / "n.h5")
    with h5py.File(path, "a") as f:
        f.move("data/demo_3", "data/demo_1_0")  # int("1_0") is 10 in Python
    with pytest.raises(DatasetError, match="malformed names"):
        EpisodeDataset(path)

    other = _copy(small_dataset, tmp_path / "other.h5")
    path = _copy(small_dataset, tmp_path / "x.h5")
    with h5py.File(path, "a") as f:
        del f["data/demo_3/actions"]
        f["data/demo_3/actions"] = h5py.ExternalLink(str(other), "data/demo_2/actions")
    with pytest.raises(DatasetError, match="external link"):
        EpisodeDataset(path)


@pytest.mark.parametrize("version", [1.9, True, "1", np.float64(1.0)])
def test_a_format_version_that_is_not_the_integer_1_is_refused(small_dataset, tmp_path, version):
    path = _copy(small_dataset, tmp_path / "d.h5")
    with h5py.File(path, "a") as f:
        f["data"].attrs["format_version"] = version
    with pytest.raises(DatasetError, match="format_version"):
        EpisodeDataset(path)


def test_deeply_nested_json_in_an_attribute_a_config_file_or_a_checkpoint_is_a_clear_error(
    small_dataset, small_policy, tmp_path, capsys
):
    nested = "[" * 100_000 + "]" * 100_000
    path = _copy(small_dataset, tmp_path / "d.h5")
    with h5py.File(path, "a") as f:
        f["data/demo_0"].attrs["reset_options"] = nested
    with pytest.raises(DatasetError, match=r"reset_options.*nested too deeply"):
        EpisodeDataset(path)

    config = tmp_path / "c.json"
    config.write_text(nested)
    assert main(["train-policy", "--config", str(config), "--data", "x", "--encoder", "y", "--out", "z"]) == 2
    err = capsys.readouterr().err
    assert f"--config {config}: JSON nested too deeply" in err and "Traceback" not in err

    policy = tmp_path / "policy"
    shutil.copytree(small_policy, policy)
    (policy / "config.json").write_text(nested)
    with pytest.raises(CheckpointError, match=r"config\.json: JSON nested too deeply"):
        load_policy_folder(policy, 0.15)


# -- collect and training ---------------------------------------------------------------------------


def test_collect_refuses_a_seed_it_cannot_store_before_recording(tmp_path, capsys):
    out = tmp_path / "d.h5"
    assert main(["collect", "--out", str(out), "--seed", str(2**70), "--quiet"]) == 2
    assert "CollectConfig.seed must lie in [0, 4294967295]" in capsys.readouterr().err
    assert not out.exists()


def test_train_encoder_refuses_demos_too_short_and_images_all_zero_leaving_no_folder(tmp_path, capsys):
    short = _write(tmp_path / "short.h5", [_demo(2, seed=i) for i in range(4)])
    out = tmp_path / "enc"
    assert main(["train-encoder", "--data", str(short), "--out", str(out), "--epochs", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "shorter than 3 frames" in err and "Traceback" not in err
    assert not out.exists()

    black = np.zeros((6, 64, 64, 3), np.uint8)
    dark = _write(tmp_path / "black.h5", [_demo(6, seed=i, images=black) for i in range(4)])
    assert main(["train-encoder", "--data", str(dark), "--out", str(out), "--epochs", "1", "--quiet"]) == 2
    assert "every training image is the same (each pixel 0)" in capsys.readouterr().err
    assert not out.exists()


def test_train_policy_refuses_one_step_demos_and_joints_outside_the_task_limits(small_encoder, tmp_path, capsys):
    one_step = _write(tmp_path / "one.h5", [_demo(1, seed=i) for i in range(4)])
    out = tmp_path / "pol"
    args = ["--encoder", str(small_encoder), "--out", str(out), "--epochs", "1", "--quiet"]
    assert main(["train-policy", "--data", str(one_step), *args]) == 2
    assert "1 step(s): train-policy needs demos of at least 2" in capsys.readouterr().err
    assert not out.exists()

    joints = np.zeros((6, 5), np.float32)
    joints[3, 2] = 10.0  # ten radians past a limit of 0.4
    wild = _write(tmp_path / "wild.h5", [_demo(6, seed=0, joints=joints), _demo(6, seed=1)])
    assert main(["train-policy", "--data", str(wild), *args]) == 2
    err = capsys.readouterr().err
    assert "demo_0" in err and "joint 2 = 10.000 rad at step 3 lies outside the task's limits" in err
    assert not out.exists()


def test_train_prints_a_train_loss_when_no_demo_is_held_out(small_dataset, small_encoder, tmp_path, capsys):
    out = tmp_path / "pol"
    args = ["--data", str(small_dataset), "--encoder", str(small_encoder), "--out", str(out), "--epochs", "1"]
    assert main(["train-policy", *args, "--val-share", "0", "--hidden", "8", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "train loss (no validation split)" in printed and "val loss" not in printed


TRAIN_ENCODER = [sys.executable, "-m", "visuomotor.cli", "train-encoder"]


def test_a_full_disk_while_saving_the_encoder_is_a_clear_error_and_leaves_no_checkpoint(small_dataset, tmp_path):
    out = tmp_path / "enc"

    def small_files() -> None:  # writes past 64 KiB fail with EFBIG, as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 << 10, 64 << 10))

    proc = subprocess.run(
        [*TRAIN_ENCODER, "--data", str(small_dataset), "--out", str(out), "--epochs", "1", "--points", "8", "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=small_files,
    )
    assert proc.returncode == 2, proc.stderr
    assert "cannot write" in proc.stderr and "Traceback" not in proc.stderr
    assert not (out / "config.json").exists() and not list(out.glob(".staged*"))


def test_many_more_workers_than_cores_are_bounded(capsys):
    from visuomotor.runtime.workers import bounded_workers, usable_cores

    assert bounded_workers(1) == 1
    assert bounded_workers(64) == min(64, usable_cores())
    if usable_cores() < 64:
        assert f"--workers 64 on {usable_cores()} cores" in capsys.readouterr().err


# -- the policy against the task or the robot -------------------------------------------------------


def test_a_policy_whose_encoder_configuration_changed_is_refused(small_policy, tmp_path):
    policy = tmp_path / "policy"
    shutil.copytree(small_policy, policy)
    cfg = json.loads((policy / "encoder" / "config.json").read_text())
    cfg["config"]["temperature"] = 50.0
    (policy / "encoder" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="not the encoder configuration this policy was trained with"):
        load_policy_folder(policy, 0.15)


def test_run_refuses_a_policy_of_another_task_before_the_first_command(small_policy, capsys):
    rc = main(["run", "--policy", str(small_policy), "--task", "fetch-push", "--episodes", "1", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "a policy of another" in err and "Traceback" not in err


def test_run_json_keeps_a_finished_file_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "r.json"
    args = ["run", "--policy", "expert", "--episodes", "1", "--json", str(out), "--quiet"]
    assert main(args) == 0
    first = out.read_text()
    assert main(["run", "--policy", "expert", "--episodes", "2", "--json", str(out), "--quiet"]) == 2
    assert "holds the results of a finished run (1 episodes); pass --overwrite" in capsys.readouterr().err
    assert out.read_text() == first
    assert main([*args[:4], "2", *args[5:], "--overwrite"]) == 0
    assert json.loads(out.read_text())["episodes"] == 2
