"""`occvla train` at its boundaries: config values of the wrong type refused by field name, a checkpoint
save that runs out of disk leaves nothing behind and says how much it needed, a malformed manifest
refused on --resume, a resume on other data refused naming both, a non-finite loss naming its frames.
(SIGKILL during a save then an exact resume, corrupt / incomplete checkpoints, non-finite loss and an
unloadable frame: tests/train/test_vqvae_training.py and tests/train/test_checkpoint.py.)"""

from __future__ import annotations

import errno
import json
import re
from dataclasses import fields
from pathlib import Path

import pytest
import torch
from safetensors import SafetensorError
from torch import nn

from occvla.cli import main
from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    FORMAT,
    MANIFEST_FILE,
    CheckpointError,
    TrainerState,
    list_checkpoints,
    resolve_checkpoint,
)
from occvla.models.stage import Stage
from occvla.train import checkpoint as ckpt
from occvla.train.config import OptimConfig, ParallelConfig, TrainConfig
from occvla.train.data_source import DATA_SOURCE_FILE, record_data
from occvla.train.loop import NonFiniteLossError, train
from occvla.train.stages import resolve_config
from occvla.train.vqvae_task import build_vqvae_task

from .boundaries_world import micro_world

_BOOL_FIELDS = [(prefix, f.name) for prefix, cls in (("", TrainConfig), ("optim.", OptimConfig),
                                                      ("parallel.", ParallelConfig))
                for f in fields(cls) if f.type == "bool"]
_PATH_FIELDS = ("model_config", "backbone_dir", "init_from", "vqvae_from")


def _train_cli(out: Path, data: Path, *extra: str) -> int:
    return main(["train", "--config", "tiny", "--stage", "vqvae", "--data", str(data), "--out", str(out),
                 "--no-progress", *extra])


def test_every_bool_field_is_found():
    assert {name for _, name in _BOOL_FIELDS} >= {"bf16_autocast", "activation_checkpointing", "find_unused_parameters"}


@pytest.mark.parametrize(("prefix", "name"), _BOOL_FIELDS)
def test_a_bool_field_refuses_what_is_not_true_or_false(tmp_path, capsys, prefix, name):
    for value in ("maybe", "1", "null"):
        assert _train_cli(tmp_path / "run", tmp_path, "--set", f"{prefix}{name}={value}") == 1
        err = capsys.readouterr().err
        assert f".{name} must be true or false, got" in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("name", _PATH_FIELDS)
def test_a_path_field_refuses_what_is_not_a_string(tmp_path, capsys, name):
    assert _train_cli(tmp_path / "run", tmp_path, "--set", f"{name}=123") == 1
    assert f"TrainConfig.{name} must be a path (a non-empty string) or null, got 123" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


# --- checkpoints: disk full, malformed manifest, other data ----------------------------------------

def _small_model(width: int = 64):
    torch.manual_seed(0)
    model = nn.Linear(width, width)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.randn(2, width)).sum().backward()
    optimizer.step()
    return model, optimizer


def _state(step: int) -> TrainerState:
    return TrainerState(step=step, samples_seen=step, world_size=1, schedule={}, config={"stage": "vqvae"})


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("where", ["trainer.json", "manifest.json", "model.safetensors"])
def test_a_save_that_runs_out_of_disk_leaves_nothing_and_says_what_it_needed(tmp_path, monkeypatch, where):
    # 512 wide: the MiB stated (one decimal) is 3.0, not a 0.0 that a wrong byte count would print too
    width = 512
    model, optimizer = _small_model(width)
    good = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(2), keep_last=3)
    before = _snapshot(tmp_path)
    if where.endswith(".json"):
        real = ckpt._fsync_write_text

        def full_disk(path, text):
            if path.name == where:
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
            real(path, text)

        monkeypatch.setattr(ckpt, "_fsync_write_text", full_disk)
    else:
        def full_disk(tensors, filename, metadata=None):  # how safetensors reports it
            raise SafetensorError('Error while serializing: IoError(Os { code: 28, kind: StorageFull, message: '
                                  '"No space left on device" })')

        monkeypatch.setattr(ckpt, "save_file", full_disk)
    needed_mib = 3 * (width * width + width) * 4 / 2**20  # weights + AdamW's two moments, float32
    assert f"{needed_mib:.1f}" == "3.0"
    with pytest.raises(CheckpointError, match=re.escape(
            f"checkpoint {tmp_path / 'step_00000004'}: no space left on the device: the checkpoint needs about "
            f"{needed_mib:.1f} MiB and ")) as error:
        ckpt.save_checkpoint(tmp_path, model, optimizer, _state(4), keep_last=3)
    assert "MiB are free in" in str(error.value) and "the checkpoints before it are intact" in str(error.value)
    assert _snapshot(tmp_path) == before  # no .tmp- folder; the previous checkpoint byte for byte
    assert resolve_checkpoint(tmp_path) == good


def _fake_run(run: Path, data: Path) -> Path:
    model, optimizer = _small_model()
    checkpoint = ckpt.save_checkpoint(run / CHECKPOINTS_DIR, model, optimizer, _state(1), keep_last=1)
    record_data(run, data)
    return checkpoint


@pytest.mark.parametrize("manifest", [{"format": FORMAT}, ["model.safetensors"]])
def test_resume_refuses_a_manifest_without_files_naming_it(tmp_path, capsys, manifest):
    checkpoint = _fake_run(tmp_path / "run", tmp_path)
    (checkpoint / MANIFEST_FILE).write_text(json.dumps(manifest))
    assert _train_cli(tmp_path / "run", tmp_path, "--resume") == 1
    assert f"checkpoint {checkpoint} is corrupt: manifest.json" in capsys.readouterr().err


def test_resume_on_other_data_is_refused_naming_both(tmp_path, capsys):
    first, other = tmp_path / "data_a", tmp_path / "data_b"
    first.mkdir(), other.mkdir()
    _fake_run(tmp_path / "run", first)
    before = _snapshot(tmp_path / "run")
    assert _train_cli(tmp_path / "run", other, "--resume") == 1
    err = capsys.readouterr().err
    assert f"was trained on --data {first.resolve()}; resuming it on --data {other.resolve()} would not" in err
    assert f"put its new path in {tmp_path / 'run' / DATA_SOURCE_FILE}" in err
    assert _snapshot(tmp_path / "run") == before


# --- a non-finite loss names the frames of its step -------------------------------------------------

def test_a_non_finite_loss_names_the_frames_of_the_step(tmp_path):
    occ3d = micro_world() / "occ3d"

    def builder(config, info):
        task = build_vqvae_task(config, info, occ3d)
        real_loss = task.loss_fn

        def loss_that_is_nan(model, batch):
            out = real_loss(model, batch)
            out.total = out.total * float("nan")
            return out

        task.loss_fn = loss_that_is_nan
        return task

    config = resolve_config("tiny", Stage.VQVAE, ["global_batch_size=2", "micro_batch_size=1", "max_steps=2",
                                                  "val_batches=0"])
    with pytest.raises(NonFiniteLossError) as error:
        train(config, builder, tmp_path / "run", progress=False, data=occ3d)
    message = str(error.value)
    assert "non-finite loss at step 1" in message
    named = re.search(r"the step's frames \(process 0\): (.*)$", message).group(1).split(", ")
    known = {p.name for p in (occ3d / "gts").glob("*/*")}
    assert len(named) == 2 and set(named) <= known, (named, known)
    assert list_checkpoints(tmp_path / "run" / CHECKPOINTS_DIR) == []
    assert json.loads((tmp_path / "run" / DATA_SOURCE_FILE).read_text()) == {"data": str(occ3d.resolve())}

