import contextlib
import json

import pytest
import torch
from torch import nn

from visuomotor.cli import main
from visuomotor.encoders import load_encoder
from visuomotor.encoders.train import EncoderTrainConfig, train_encoder
from visuomotor.training.loop import NonFiniteLossError, TrainConfig, fit


class _Regression(nn.Module):
    """y = 2x + 1 by least squares; ``poison`` batches carry a NaN target."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(1, 1)

    def loss(self, batch):
        x, y = batch
        loss = torch.mean((self.lin(x) - y) ** 2)
        return loss, {}


def _batches(epoch, poison_epoch=None):
    g = torch.Generator().manual_seed(epoch)
    x = torch.rand(8, 1, generator=g)
    y = 2 * x + 1
    if epoch == poison_epoch:
        y = y * float("nan")
    return [(x, y)]


def test_nan_loss_stops_without_touching_the_last_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = _Regression()
    fit(model, _batches, lambda: _batches(0), TrainConfig(epochs=2), tmp_path, progress=False)
    last = (tmp_path / "train_state" / "last.safetensors").read_bytes()
    best = (tmp_path / "train_state" / "best.safetensors").read_bytes()
    with pytest.raises(NonFiniteLossError, match=r"epoch 3, step 0; the last good checkpoint \(epoch 2\)"):
        fit(
            model,
            lambda e: _batches(e, poison_epoch=3),
            lambda: _batches(0),
            TrainConfig(epochs=4),
            tmp_path,
            resume=True,
            progress=False,
        )
    assert (tmp_path / "train_state" / "last.safetensors").read_bytes() == last
    assert (tmp_path / "train_state" / "best.safetensors").read_bytes() == best


def test_cosine_schedule_resumes_bit_exact_after_a_crash(tmp_path):
    cfg = TrainConfig(epochs=5, lr=0.1, lr_schedule="cosine")
    assert cfg.lr_at(1) == pytest.approx(0.1) and cfg.lr_at(5) == pytest.approx(0.1 * cfg.lr_final)
    torch.manual_seed(0)
    straight = _Regression()
    fit(straight, _batches, lambda: _batches(0), cfg, tmp_path / "a", progress=False)

    def crash_at_3(epoch):
        if epoch == 3:
            raise KeyboardInterrupt  # the process dies in epoch 3
        return _batches(epoch)

    torch.manual_seed(0)
    with pytest.raises(KeyboardInterrupt):
        fit(_Regression(), crash_at_3, lambda: _batches(0), cfg, tmp_path / "b", progress=False)
    resumed = _Regression()
    fit(resumed, _batches, lambda: _batches(0), cfg, tmp_path / "b", resume=True, progress=False)
    for x, y in zip(straight.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(x, y)


def test_snapshots_hold_the_weights_of_their_epochs_and_leave_training_unchanged(tmp_path):
    from safetensors.torch import load_file

    from visuomotor.training.loop import snapshot_path

    torch.manual_seed(0)
    plain = _Regression()
    fit(plain, _batches, lambda: _batches(0), TrainConfig(epochs=4, keep="last"), tmp_path / "a", progress=False)
    torch.manual_seed(0)
    snap = _Regression()
    cfg = TrainConfig(epochs=4, keep="last", snapshot_every=2)
    fit(snap, _batches, lambda: _batches(0), cfg, tmp_path / "b", progress=False)
    assert sorted(p.name for p in (tmp_path / "b" / "train_state").glob("epoch_*")) == [
        "epoch_0002.safetensors",
        "epoch_0004.safetensors",
    ]
    for x, y in zip(plain.state_dict().values(), snap.state_dict().values(), strict=True):
        assert torch.equal(x, y)  # the snapshots change nothing in training
    last = load_file(str(snapshot_path(tmp_path / "b", 4)))
    assert all(torch.equal(last[k], v) for k, v in snap.state_dict().items())
    early = load_file(str(snapshot_path(tmp_path / "b", 2)))
    assert not torch.equal(early["lin.weight"], last["lin.weight"])
    with pytest.raises(ValueError, match="snapshot_every"):
        TrainConfig(snapshot_every=-1)


def test_the_validation_loss_every_n_epochs_changes_no_weight_and_best_picks_among_those(tmp_path):
    runs = {}
    for every in (1, 3):
        torch.manual_seed(0)
        runs[every] = _Regression()
        cfg = TrainConfig(epochs=7, keep="last", val_every=every)
        runs[every].result = fit(runs[every], _batches, lambda: _batches(0), cfg, tmp_path / str(every), progress=False)
    for x, y in zip(runs[1].state_dict().values(), runs[3].state_dict().values(), strict=True):
        assert torch.equal(x, y)  # validation reads the model, never the training's batches or its RNG
    history = runs[3].result["history"]
    assert [h["epoch"] for h in history if "val/loss" in h] == [3, 6, 7] and len(history) == 7
    measured = {h["epoch"]: h["val/loss"] for h in runs[1].result["history"] if h["epoch"] in (3, 6, 7)}
    assert runs[3].result["best_epoch"] == min(measured, key=measured.__getitem__)
    with pytest.raises(ValueError, match="val_every"):
        TrainConfig(val_every=0)


def test_existing_run_needs_resume(tmp_path):
    fit(_Regression(), _batches, lambda: _batches(0), TrainConfig(epochs=1), tmp_path, progress=False)
    with pytest.raises(FileExistsError, match="--resume"):
        fit(_Regression(), _batches, lambda: _batches(0), TrainConfig(epochs=1), tmp_path, progress=False)


# The CAE goes through the same loop and checkpoint code: make test keeps the spatial one (make test-all both).
@pytest.mark.parametrize("model", ["spatial", pytest.param("cae", marks=pytest.mark.slow)])
def test_resume_equals_uninterrupted_and_checkpoint_round_trip(small_dataset, tmp_path, model):
    def cfg(out, epochs, **kw):
        return EncoderTrainConfig(
            data=str(small_dataset),
            out=str(out),
            model=model,
            epochs=epochs,
            val_share=0.25,
            points=8,
            features=8,
            **kw,
        )

    train_encoder(cfg(tmp_path / "straight", 2), progress=False)
    # The state a run killed during epoch 2 leaves: epoch 1 finished and saved.
    train_encoder(cfg(tmp_path / "resumed", 1), progress=False)
    with pytest.raises(ValueError, match="different configuration"):
        train_encoder(cfg(tmp_path / "resumed", 2, lr=1e-2), resume=True, progress=False)
    with pytest.raises(FileExistsError, match="--resume"):
        train_encoder(cfg(tmp_path / "resumed", 2), progress=False)
    train_encoder(cfg(tmp_path / "resumed", 2), resume=True, progress=False)
    a, b = load_encoder(tmp_path / "straight"), load_encoder(tmp_path / "resumed")
    for (k, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y), k
    doc = json.loads((tmp_path / "straight" / "config.json").read_text())
    assert doc["kind"] == "encoder" and doc["model"] == model and doc["train"]["epochs"] == 2
    for name in ("loss_curves.png", "reconstructions.png", "metrics.jsonl", "model.safetensors"):
        assert (tmp_path / "straight" / name).is_file()
    assert (tmp_path / "straight" / "keypoints.json").is_file() == (model == "spatial")
    assert len((tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()) == 2


def test_train_and_evaluate_encoder_commands(small_dataset, tmp_path, capsys, monkeypatch):
    out = tmp_path / "enc"
    rc = main(
        [
            "train-encoder",
            "--data",
            str(small_dataset),
            "--model",
            "spatial",
            "--out",
            str(out),
            "--epochs",
            "1",
            "--points",
            "8",
            "--val-share",
            "0.25",
            "--max-demos",
            "3",
            "--quiet",
        ]
    )
    assert rc == 0
    split = json.loads((out / "config.json").read_text())["data"]
    assert sorted(split["train_demos"] + split["val_demos"]) == [0, 1, 2]  # the file's first 3 of 4 demos
    kp = json.loads((out / "keypoints.json").read_text())
    assert len(kp["points"]) == 8 and kp["kept"] and all("reason" in r for r in kp["points"])
    js = tmp_path / "eval.json"
    video = tmp_path / "points.mp4"
    assert (
        main(
            [
                "evaluate-encoder",
                "--encoder",
                str(out),
                "--data",
                str(small_dataset),
                "--json",
                str(js),
                "--video",
                str(video),
            ]
        )
        == 0
    )
    doc = json.loads(js.read_text())
    for key in ("block_error_cm", "best_point", "reconstruction_mse", "kept_points"):
        assert key in doc
    for part in ("all", "arm_home"):
        assert set(doc["block_error_cm"][part]) >= {"mean", "p95"}
        assert set(doc["best_point"][part]) >= {"mean", "p95"}
    assert doc["block_error_cm"]["arm_home"]["frames"] > 0
    assert doc["best_point"]["index"] in doc["kept_points"] == kp["kept"]
    assert video.stat().st_size > 1000
    assert "best point" in capsys.readouterr().out
    # Without --fit-data the recorded training file is used only when it is there with its content.
    cfg_path = out / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["data"]["path"] = "data.h5"  # as recorded by a train-encoder run in another folder
    cfg_path.write_text(json.dumps(cfg))
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate-encoder", "--encoder", str(out), "--data", str(small_dataset)]) == 2
    assert "its training file 'data.h5' is not here" in capsys.readouterr().err
    (tmp_path / "data.h5").write_bytes(b"another file")
    assert main(["evaluate-encoder", "--encoder", str(out), "--data", str(small_dataset)]) == 2
    assert "data.h5 is not the file the encoder was trained on" in capsys.readouterr().err


def test_bad_datasets_stop_with_a_clear_message(small_dataset, tmp_path):
    from visuomotor.data.episodes import DatasetError, EpisodeWriter
    from visuomotor.envs import ENV_ID

    empty = tmp_path / "empty.h5"
    EpisodeWriter(empty, ENV_ID, {}, 10.0).close()
    with pytest.raises(DatasetError, match="holds no demos"):
        train_encoder(EncoderTrainConfig(data=str(empty), out=str(tmp_path / "a")), progress=False)
    with pytest.raises(DatasetError, match=r"images are 64x64, expected 32x32 \(--image-size\)"):
        train_encoder(
            EncoderTrainConfig(data=str(small_dataset), out=str(tmp_path / "b"), image_size=32), progress=False
        )
    assert not (tmp_path / "b" / "model.safetensors").exists()


def test_a_finished_checkpoint_is_replaced_only_with_overwrite(small_dataset, small_encoder, tmp_path, capsys):
    """A folder holding a finished checkpoint and no training state (e.g. a policy's ``encoder/``) is not
    silently trained over: exit 2 naming it, and ``--overwrite`` to replace it."""
    import shutil

    from visuomotor.cli import main

    folder = tmp_path / "policy" / "encoder"
    shutil.copytree(small_encoder, folder, ignore=shutil.ignore_patterns("train_state"))
    before = (folder / "model.safetensors").read_bytes()
    args = ["train-encoder", "--data", str(small_dataset), "--model", "spatial", "--out", str(folder)]
    args += ["--epochs", "1", "--points", "8", "--quiet"]
    assert main(args) == 2
    assert "holds a finished checkpoint" in capsys.readouterr().err
    assert (folder / "model.safetensors").read_bytes() == before
    assert main([*args, "--overwrite"]) == 0
    assert (folder / "train_state").is_dir()  # a folder with a run of its own: --overwrite starts a new run
    assert main([*args, "--overwrite", "--seed", "1"]) == 0
    assert load_encoder(folder) is not None


def test_resume_refuses_a_data_file_whose_content_changed(small_dataset, tmp_path):
    """The run records its data file's content hash; resuming on a file replaced at the same path (here:
    one attribute changed) is refused instead of training on other data."""
    import shutil

    import h5py

    from visuomotor.encoders.train import EncoderTrainConfig, train_encoder

    data = tmp_path / "data.h5"
    shutil.copyfile(small_dataset, data)
    cfg = EncoderTrainConfig(data=str(data), out=str(tmp_path / "enc"), epochs=1, points=8, val_share=0.25)
    train_encoder(cfg, progress=False)
    with h5py.File(data, "a") as f:
        f.attrs["note"] = "edited"
    more = EncoderTrainConfig(data=str(data), out=str(tmp_path / "enc"), epochs=2, points=8, val_share=0.25)
    with pytest.raises(ValueError, match="content changed"):
        train_encoder(more, resume=True, progress=False)


def test_a_save_killed_at_any_point_leaves_the_old_checkpoint_or_the_new_one_whole(tmp_path, monkeypatch):
    """``save_checkpoint`` over an existing checkpoint, interrupted at each of its file moves in turn: the
    folder then reads as entirely the old checkpoint or entirely the new one, never a mix."""
    import os

    import torch

    from visuomotor.training import checkpoint as ckpt

    def save(folder, value):
        ckpt.save_checkpoint(
            folder,
            "encoder",
            "toy",
            {"v": value},
            {"w": torch.full((3,), float(value))},
            {"note": value},
            {"keypoints.json": f'{{"v": {value}}}'.encode(), "encoder/config.json": f'{{"v": {value}}}'.encode()},
        )

    def read(folder):
        doc = ckpt.read_checkpoint_config(folder, "encoder")
        w = float(ckpt.load_tensors(folder / "model.safetensors")["w"][0])
        extra = [json.loads((folder / p).read_text())["v"] for p in ("keypoints.json", "encoder/config.json")]
        assert not list(folder.glob(f"{ckpt.STAGED}*"))
        return {doc["config"]["v"], doc["note"], w, *extra}

    real_replace, outcomes = os.replace, set()
    for crash_at in range(1, 8):
        folder = tmp_path / f"c{crash_at}"
        save(folder, 1)
        calls = []

        def replace(src, dst, crash_at=crash_at, calls=calls):
            calls.append(dst)
            if len(calls) == crash_at:
                raise KeyboardInterrupt  # the process dies here
            real_replace(src, dst)

        monkeypatch.setattr(ckpt.os, "replace", replace)
        with contextlib.suppress(KeyboardInterrupt):
            save(folder, 2)
        monkeypatch.setattr(ckpt.os, "replace", real_replace)
        values = read(folder)
        assert values in ({1}, {2}), f"crash at move {crash_at}: a mix of saves {values}"
        outcomes.add(min(values))
    assert outcomes == {1, 2}  # some crashes came before the commit point, some after
    # A save in progress in another (running) process is left alone by a reader; a dead one's is dropped.
    folder = tmp_path / "c1"
    for pid, kept in ((os.getppid(), True), (2**22 + 12345, False)):
        other = folder / f"{ckpt.STAGED}.{pid}"
        other.mkdir()
        (other / "model.safetensors").write_bytes(b"half written")
        assert ckpt.read_checkpoint_config(folder, "encoder")["config"] == {"v": 1}
        assert other.exists() == kept
        if kept:
            (other / "model.safetensors").unlink()
            other.rmdir()


def test_a_folder_replaced_by_another_is_never_half_there(tmp_path, monkeypatch):
    """``replace_folder`` (the encoder candidates' final copy): killed between its two renames it leaves
    the old folder whole as ``.old`` and no half folder; the next call puts the new one in place and
    clears the rest."""
    import os

    from visuomotor.training import checkpoint as ckpt

    def folder(name, text):
        (tmp_path / name).mkdir()
        (tmp_path / name / "f.txt").write_text(text)
        return tmp_path / name

    target, new = folder("enc", "old"), folder("enc.tmp", "new")
    real, calls = os.replace, []

    def killed_second(a, b):
        calls.append((a, b))
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(a, b)

    monkeypatch.setattr(ckpt.os, "replace", killed_second)
    with pytest.raises(KeyboardInterrupt):
        ckpt.replace_folder(new, target)
    monkeypatch.setattr(ckpt.os, "replace", real)
    assert not target.exists() and (tmp_path / "enc.old" / "f.txt").read_text() == "old"
    ckpt.replace_folder(new, target)
    assert (target / "f.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["enc"]


def test_weights_replaced_behind_config_json_are_refused(tmp_path):
    import torch

    from visuomotor.training import checkpoint as ckpt

    for folder, value in ((tmp_path / "a", 1.0), (tmp_path / "b", 2.0)):
        ckpt.save_checkpoint(folder, "encoder", "toy", {}, {"w": torch.full((3,), value)})
    (tmp_path / "a" / "model.safetensors").write_bytes((tmp_path / "b" / "model.safetensors").read_bytes())
    with pytest.raises(ckpt.CheckpointError, match=r"not the file config\.json was saved with"):
        ckpt.read_checkpoint_config(tmp_path / "a", "encoder")


def test_a_pickle_payload_in_place_of_weights_or_training_state_is_refused_unread(small_encoder, tmp_path):
    import pickle
    import shutil

    from visuomotor.training.checkpoint import CheckpointError, load_tensors

    class Payload:
        def __reduce__(self):
            return (print, ("unpickled!",))

    folder = tmp_path / "enc"
    shutil.copytree(small_encoder, folder)
    payload = pickle.dumps({"w": Payload()})
    (folder / "model.safetensors").write_bytes(payload)
    doc = json.loads((folder / "config.json").read_text())
    doc.pop("weights_sha256", None)  # as a folder written before the weights' hash was recorded
    (folder / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_encoder(folder)
    (tmp_path / "last.safetensors").write_bytes(payload)
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_tensors(tmp_path / "last.safetensors")
