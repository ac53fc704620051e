"""Checkpoint format: safetensors + JSON only, atomic, verified, newest complete one chosen."""

import json
import random

import numpy as np
import pytest
import torch
from torch import nn

from occvla.train import checkpoint as ckpt


def _model_and_optimizer(seed: int):
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    optimizer = torch.optim.AdamW([{"params": model.parameters(), "name": "all", "peak_lr": 1e-2}], lr=1e-2)
    model(torch.randn(3, 4)).square().sum().backward()
    optimizer.step()
    return model, optimizer


def _state(step: int) -> ckpt.TrainerState:
    return ckpt.TrainerState(step=step, samples_seen=step * 4, world_size=1, schedule={"step": step}, config={"seed": 0})


def test_save_then_load_restores_weights_optimizer_and_every_rng(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    random.seed(5), np.random.seed(5), torch.manual_seed(5)
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(3), keep_last=2)
    expected = (random.random(), np.random.rand(), torch.rand(1))
    other, other_opt = _model_and_optimizer(1)
    state = ckpt.load_training_state(path, other, other_opt)
    assert state.step == 3 and state.samples_seen == 12
    for a, b in zip(model.state_dict().values(), other.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    sa, sb = optimizer.state_dict(), other_opt.state_dict()
    for pid in sa["state"]:
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(sa["state"][pid][key], sb["state"][pid][key])
    assert sb["param_groups"][0]["peak_lr"] == 1e-2 and sb["param_groups"][0]["name"] == "all"
    assert (random.random(), np.random.rand(), torch.rand(1)) == expected
    # Only safetensors and JSON on disk: nothing a loader would have to unpickle.
    for file in path.iterdir():
        assert file.suffix in (".safetensors", ".json"), file
        if file.suffix == ".json":
            json.loads(file.read_text())


def test_keep_last_prunes_old_checkpoints_and_resume_picks_the_newest(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    for step in (2, 4, 6):
        ckpt.save_checkpoint(tmp_path, model, optimizer, _state(step), keep_last=2)
    assert [s for s, _ in ckpt.list_checkpoints(tmp_path)] == [4, 6]
    # A half-written save (killed before its rename) is a .tmp- directory and never counts.
    (tmp_path / ".tmp-step_00000008").mkdir()
    (tmp_path / ".tmp-step_00000008" / "model.safetensors").write_bytes(b"partial")
    assert ckpt.resolve_checkpoint(tmp_path).name == "step_00000006"


def test_a_corrupt_checkpoint_is_refused_naming_the_file(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    ckpt.save_checkpoint(tmp_path, model, optimizer, _state(2), keep_last=3)
    newest = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(4), keep_last=3)
    weights = newest / ckpt.MODEL_FILE
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # same size, different content
    weights.write_bytes(bytes(data))
    with pytest.raises(ckpt.CheckpointError, match=r"corrupt: model.safetensors does not match its SHA-256.*older one is .*step_00000002"):
        ckpt.resolve_checkpoint(tmp_path)
    with pytest.raises(ckpt.CheckpointError, match="model.safetensors does not match"):
        ckpt.load_training_state(newest, model, optimizer)


def test_an_incomplete_checkpoint_is_refused(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(2), keep_last=3)
    (path / ckpt.OPTIM_TENSORS_FILE).unlink()
    with pytest.raises(ckpt.CheckpointError, match="incomplete: optimizer.safetensors is missing"):
        ckpt.verify_checkpoint(path)
    (path / ckpt.MANIFEST_FILE).unlink()
    with pytest.raises(ckpt.CheckpointError, match="incomplete: manifest.json is missing"):
        ckpt.resolve_checkpoint(path)
    truncated = tmp_path / "elsewhere"
    with pytest.raises(ckpt.CheckpointError, match="no complete checkpoint"):
        ckpt.resolve_checkpoint(truncated)
