"""Checkpoint format: safetensors + JSON only, atomic, verified, newest complete one chosen."""

import dataclasses
import json
import random
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    FORMAT,
    MANIFEST_FILE,
    MODEL_FILE,
    OPTIM_JSON_FILE,
    OPTIM_TENSORS_FILE,
    TRAINER_FILE,
    CheckpointError,
    CheckpointKeyError,
    TrainerState,
    list_checkpoints,
    load_model_weights,
    load_state_strict,
    load_trainer_state,
    load_weights_file,
    resolve_checkpoint,
    save_weights_file,
    verify_checkpoint,
)
from occvla.models.config_io import MODEL_CONFIG_FILE
from occvla.train import checkpoint as ckpt

from .runs import subprocess_env


def _model_and_optimizer(seed: int, lr: float = 1e-2):
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    optimizer = torch.optim.AdamW([{"params": model.parameters(), "name": "all", "peak_lr": lr}], lr=lr)
    model(torch.randn(3, 4)).square().sum().backward()
    optimizer.step()
    return model, optimizer


def _state(step: int) -> TrainerState:
    return TrainerState(step=step, samples_seen=step * 4, world_size=1, schedule={"step": step}, config={"seed": 0})


def test_save_then_load_restores_weights_optimizer_and_every_rng(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    random.seed(5), np.random.seed(5), torch.manual_seed(5)
    np.random.standard_normal()  # numpy's legacy generator now holds a cached gaussian: part of its state
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(3), keep_last=2)
    expected = (random.random(), np.random.rand(), np.random.standard_normal(), torch.rand(1))
    other, other_opt = _model_and_optimizer(1, lr=3e-4)  # other hyperparameters too: the groups come back
    state = ckpt.load_training_state(path, other, other_opt)
    assert state.step == 3 and state.samples_seen == 12
    for a, b in zip(model.state_dict().values(), other.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    sa, sb = optimizer.state_dict(), other_opt.state_dict()
    for pid in sa["state"]:
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(sa["state"][pid][key], sb["state"][pid][key])
    assert sb["param_groups"][0]["peak_lr"] == 1e-2 and sb["param_groups"][0]["name"] == "all"
    # Every group hyperparameter comes back (betas as a list: torch's loader keeps the JSON form).
    def hyperparameters(groups):
        return [{k: list(v) if k == "betas" else v for k, v in g.items() if k != "params"} for g in groups]

    assert hyperparameters(sb["param_groups"]) == hyperparameters(sa["param_groups"])
    assert (random.random(), np.random.rand(), np.random.standard_normal(), torch.rand(1)) == expected
    # Only safetensors and JSON on disk: nothing a loader would have to unpickle.
    for file in path.iterdir():
        assert file.suffix in (".safetensors", ".json"), file
        if file.suffix == ".json":
            json.loads(file.read_text())


def test_keep_last_prunes_old_checkpoints_and_resume_picks_the_newest(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    for step in (2, 4, 6):
        ckpt.save_checkpoint(tmp_path, model, optimizer, _state(step), keep_last=2)
    assert [s for s, _ in list_checkpoints(tmp_path)] == [4, 6]
    ckpt.save_checkpoint(tmp_path / "three", model, optimizer, _state(2), keep_last=3)
    ckpt.save_checkpoint(tmp_path / "three", model, optimizer, _state(4), keep_last=3)
    ckpt.save_checkpoint(tmp_path / "three", model, optimizer, _state(6), keep_last=3)
    assert resolve_checkpoint(tmp_path / "three").name == "step_00000006"  # the newest of three
    # A half-written save (killed before its rename) is a .tmp- directory and never counts.
    (tmp_path / ".tmp-step_00000008").mkdir()
    (tmp_path / ".tmp-step_00000008" / "model.safetensors").write_bytes(b"partial")
    assert resolve_checkpoint(tmp_path).name == "step_00000006"


def test_a_corrupt_checkpoint_is_refused_naming_the_file(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    ckpt.save_checkpoint(tmp_path, model, optimizer, _state(2), keep_last=3)
    newest = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(4), keep_last=3)
    weights = newest / MODEL_FILE
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # same size, different content
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"corrupt: model.safetensors does not match its SHA-256.*older one is .*step_00000002"):
        resolve_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="model.safetensors does not match"):
        ckpt.load_training_state(newest, model, optimizer)


def test_an_incomplete_checkpoint_is_refused(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(2), keep_last=3)
    (path / OPTIM_TENSORS_FILE).unlink()
    with pytest.raises(CheckpointError, match="incomplete: optimizer.safetensors is missing"):
        verify_checkpoint(path)
    (path / MANIFEST_FILE).unlink()
    with pytest.raises(CheckpointError, match="incomplete: manifest.json is missing"):
        resolve_checkpoint(path)
    truncated = tmp_path / "elsewhere"
    with pytest.raises(CheckpointError, match="no complete checkpoint"):
        resolve_checkpoint(truncated)


# Every file of a checkpoint is covered by the manifest, not only the weights. The messages are matched
# on the file's name only (their wording is free to change).
_MODEL_CONFIG_JSON = '{"preset": "test"}'
COVERED_FILES = [OPTIM_TENSORS_FILE, OPTIM_JSON_FILE, TRAINER_FILE, ckpt.rng_file_name(0),
                 MODEL_CONFIG_FILE]


def _full_checkpoint(root):
    model, optimizer = _model_and_optimizer(0)
    path = ckpt.save_checkpoint(root, model, optimizer, _state(2), keep_last=3, model_config_json=_MODEL_CONFIG_JSON)
    assert set(verify_checkpoint(path)["files"]) == {MODEL_FILE, *COVERED_FILES}
    return path, model, optimizer


@pytest.mark.parametrize("name", COVERED_FILES)
def test_a_corrupt_optimizer_rng_trainer_or_config_file_is_refused_naming_it(tmp_path, name):
    path, model, optimizer = _full_checkpoint(tmp_path)
    file = path / name
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit, same size: only the SHA-256 can tell
    file.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=re.escape(name)):
        verify_checkpoint(path)
    with pytest.raises(CheckpointError, match=re.escape(name)):
        ckpt.load_training_state(path, model, optimizer)
    file.write_bytes(bytes(data[:-1]))  # truncated
    with pytest.raises(CheckpointError, match=re.escape(name)):
        resolve_checkpoint(path)


def test_a_corrupt_manifest_is_refused(tmp_path):
    path, _, _ = _full_checkpoint(tmp_path)
    manifest = path / MANIFEST_FILE
    good = manifest.read_text()
    # Torn JSON (a write cut short) and a flipped hex digit in one file's recorded digest.
    manifest.write_text(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match=re.escape(MANIFEST_FILE)):
        verify_checkpoint(path)
    digest = json.loads(good)["files"][TRAINER_FILE]["sha256"]
    flipped = ("0" if digest[0] != "0" else "1") + digest[1:]
    manifest.write_text(good.replace(digest, flipped))
    with pytest.raises(CheckpointError, match=re.escape(TRAINER_FILE)):
        verify_checkpoint(path)
    manifest.write_text(good.replace(FORMAT, FORMAT + "x"))
    with pytest.raises(CheckpointError, match=re.escape(FORMAT)):
        verify_checkpoint(path)
    manifest.write_text(good)
    verify_checkpoint(path)


def test_a_manifest_that_leaves_out_the_weights_or_the_trainer_state_is_refused(tmp_path):
    path, _, _ = _full_checkpoint(tmp_path)
    manifest = path / MANIFEST_FILE
    good = json.loads(manifest.read_text())
    for left_out in (MODEL_FILE, TRAINER_FILE):
        files = {k: v for k, v in good["files"].items() if k != left_out}
        manifest.write_text(json.dumps({**good, "files": files}))
        with pytest.raises(CheckpointError, match=re.escape(left_out)):
            verify_checkpoint(path)


WORKER = Path(__file__).resolve().parent / "checkpoint_worker.py"


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    """One spawn of checkpoint_worker.py as the 2 ranks of a gloo group (its docstring says what each
    reports): (per-rank results, the checkpoints root). Shared by the tests below: the spawn and its
    imports are the cost, the rounds themselves take milliseconds."""
    tmp = tmp_path_factory.mktemp("two_ranks")
    init_file, outs = tmp / "init", [tmp / f"rank{r}.json" for r in range(2)]
    procs = [subprocess.Popen([sys.executable, str(WORKER), str(r), "2", str(init_file), str(tmp / "ckpt"),
                               str(outs[r])], env=subprocess_env()) for r in range(2)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    return [json.loads(out.read_text()) for out in outs], tmp / "ckpt"


def test_two_processes_save_and_load_one_checkpoint_with_every_ranks_rng(two_ranks):
    """Collective save and load under a 2-process gloo group (what DDP and FSDP2 runs do): rank 0
    writes the tensors and the other ranks receive them by broadcast; every rank writes and gets back
    its own RNG streams."""
    results, root = two_ranks
    for rank, result in enumerate(r["replicated"] for r in results):
        assert result["files"] == sorted([MANIFEST_FILE, MODEL_FILE, OPTIM_JSON_FILE,
                                          OPTIM_TENSORS_FILE, TRAINER_FILE,
                                          ckpt.rng_file_name(0), ckpt.rng_file_name(1)])
        assert {k: result[k] for k in ("step", "rng_equal", "weights_equal", "optimizer_equal")} == {
            "step": 3, "rng_equal": True, "weights_equal": True, "optimizer_equal": True}, rank
    path = resolve_checkpoint(root / "replicated")
    rng = [json.loads((path / ckpt.rng_file_name(r)).read_text()) for r in range(2)]
    assert rng[0]["torch_cpu"] != rng[1]["torch_cpu"]  # each rank's own stream, not rank 0's twice


def test_only_rank_0_holds_the_gathered_state_in_a_save_and_reads_the_tensors_in_a_load(two_ranks):
    """Host memory holds one full copy of the weights and optimizer state per node, not one per
    process (for the 3B model, AdamW's state alone is ~24 GB a copy; with cpu_offload=False it
    would sit in every GPU's memory as well): in a save the gather (full_state_dict and cpu_offload
    both on) hands rank 0 the full state and the other ranks nothing, and in a load only rank 0 reads
    the tensor files, which it broadcasts."""
    results, _ = two_ranks
    rank0, rank1 = (r["replicated"] for r in results)
    # toy model: 4 weights; AdamW: exp_avg, exp_avg_sq and step for each
    assert rank0["gathered_in_save"] == {"model": 4, "optimizer": 12}
    assert rank1["gathered_in_save"] == {"model": 0, "optimizer": 0}
    assert rank0["read_in_load"] == [MODEL_FILE, OPTIM_TENSORS_FILE]
    assert rank1["read_in_load"] == []
    assert rank1["weights_equal"] and rank1["optimizer_equal"]  # what rank 1 did not read reached it anyway


def test_fsdp2_ranks_save_the_full_weights_and_get_their_own_shards_back(two_ranks):
    """Under FSDP2 each rank holds a shard; the checkpoint must hold the whole (unsharded) tensors
    (what inference and a resume on another process count load), and a load must give every rank its
    own shard of the weights and of AdamW's moments again."""
    results, root = two_ranks
    assert results[0]["fsdp2"] == {"saved_keys_equal": True, "saved_is_full": True, "shards_equal": True,
                                   "optimizer_shards_equal": True}
    assert results[1]["fsdp2"] == {"shards_equal": True, "optimizer_shards_equal": True}
    verify_checkpoint(resolve_checkpoint(root / "fsdp2"))


def test_a_run_directory_resolves_to_its_newest_checkpoint_and_a_step_saved_again_replaces_it(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    root = tmp_path / "run" / CHECKPOINTS_DIR
    for step in (2, 4):
        ckpt.save_checkpoint(root, model, optimizer, _state(step), keep_last=3)
    assert resolve_checkpoint(tmp_path / "run") == root / "step_00000004"
    # Re-saving a step (after a resume) replaces the old directory whole, leaving nothing beside it.
    with torch.no_grad():
        model[0].weight.add_(1.0)
    ckpt.save_checkpoint(root, model, optimizer, _state(4), keep_last=3)
    assert sorted(p.name for p in root.iterdir()) == ["step_00000002", "step_00000004"]
    assert torch.equal(load_model_weights(tmp_path / "run")["0.weight"], model[0].weight)


def test_a_corrupt_newest_checkpoint_names_the_next_older_one_or_says_there_is_none(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    only = ckpt.save_checkpoint(tmp_path / "one", model, optimizer, _state(2), keep_last=3)
    (only / TRAINER_FILE).write_text("{}")
    with pytest.raises(CheckpointError, match="trainer.json") as refused:
        resolve_checkpoint(tmp_path / "one")
    assert "step_0" not in str(refused.value).split("trainer.json")[-1]  # no older directory to offer
    for step in (2, 4, 6):
        newest = ckpt.save_checkpoint(tmp_path / "three", model, optimizer, _state(step), keep_last=3)
    (newest / TRAINER_FILE).write_text("{}")
    with pytest.raises(CheckpointError, match="step_00000004") as refused:
        resolve_checkpoint(tmp_path / "three")
    assert "step_00000002" not in str(refused.value)


def test_tied_weights_are_stored_once_and_load_under_both_names(tmp_path):
    torch.manual_seed(0)
    model = nn.Sequential(nn.Embedding(5, 3), nn.Linear(3, 5, bias=False))
    model[1].weight = model[0].weight  # as PaliGemma ties lm_head to the token embedding
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(1), keep_last=1)
    from safetensors.torch import load_file

    assert set(load_file(str(path / MODEL_FILE))) == {"0.weight"}
    weights = load_model_weights(path)
    assert set(weights) == {"0.weight", "1.weight"} and torch.equal(weights["1.weight"], model[0].weight)
    other = nn.Sequential(nn.Embedding(5, 3), nn.Linear(3, 5, bias=False))
    other[1].weight = other[0].weight
    ckpt.load_training_state(path, other, torch.optim.AdamW(other.parameters(), lr=1e-2))
    assert torch.equal(other[0].weight, model[0].weight) and other[1].weight is other[0].weight


def test_weights_of_another_architecture_are_refused(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(1), keep_last=1)
    wider = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2), nn.Linear(2, 2))
    with pytest.raises(RuntimeError, match="3.weight"):  # torch's strict load names the missing key
        ckpt.load_training_state(path, wider, torch.optim.AdamW(wider.parameters(), lr=1e-2))


@pytest.mark.parametrize("content, problem", [
    ("[]", "malformed"), ('{"step": 1}', "samples_seen"), ('{"step": "x", "samples_seen": 0, "world_size": 1, '
                                                         '"schedule": {}, "config": {}}', "malformed"),
    ('{"step": 1, "samples_seen": 0, "world_size": 1, "schedule": [], "config": {}}', "schedule"),
    (None, "missing")])
def test_a_malformed_trainer_state_is_refused_naming_the_file(tmp_path, content, problem):
    (tmp_path / "step_00000001").mkdir()
    if content is not None:
        (tmp_path / "step_00000001" / TRAINER_FILE).write_text(content)
    with pytest.raises(CheckpointError, match=rf"trainer\.json.*{problem}|{problem}.*trainer\.json"):
        load_trainer_state(tmp_path / "step_00000001")


def test_a_checkpoint_of_another_process_count_leaves_this_processs_rng_alone(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    saved = TrainerState(step=2, samples_seen=8, world_size=2, schedule={}, config={})
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, saved, keep_last=1)  # its rank 0 file exists
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    expected = (random.random(), np.random.rand(), torch.rand(1))
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    assert ckpt.load_training_state(path, model, optimizer).world_size == 2
    assert (random.random(), np.random.rand(), torch.rand(1)) == expected  # the caller reseeds (loop.py)


@pytest.mark.skipif(torch.cuda.is_available(), reason="what a CPU-only machine does with a GPU run's RNG")
def test_a_gpu_runs_cuda_rng_state_is_skipped_on_a_cpu_only_machine():
    state = ckpt.capture_rng_state()
    expected = torch.rand(1)
    ckpt.restore_rng_state({**state, "torch_cuda": [[0] * 16]})
    assert torch.equal(torch.rand(1), expected)


def test_the_manifest_needs_the_weights_and_trainer_state_and_plain_entries(tmp_path):
    path, _, _ = _full_checkpoint(tmp_path)
    manifest = path / MANIFEST_FILE
    good = json.loads(manifest.read_text())
    minimal = {k: v for k, v in good["files"].items() if k in (MODEL_FILE, TRAINER_FILE)}
    manifest.write_text(json.dumps({**good, "files": minimal}))
    verify_checkpoint(path)  # the two it needs, nothing more
    entry = good["files"][TRAINER_FILE]
    for bad in ({"../trainer.json": entry}, {".hidden": entry}, {OPTIM_JSON_FILE: {**entry, "bytes": "12"}},
                {OPTIM_JSON_FILE: {**entry, "sha256": 0}}, {OPTIM_JSON_FILE: [entry]}):
        manifest.write_text(json.dumps({**good, "files": {**minimal, **bad}}))
        with pytest.raises(CheckpointError, match=re.escape(MANIFEST_FILE)):
            verify_checkpoint(path)


def test_strict_loading_names_a_weight_larger_or_smaller_than_the_models():
    for rows in (2, 4):  # smaller and larger than the model's 3 (shapes compare unequal either way)
        state = {"weight": torch.zeros(rows, 2), "bias": torch.zeros(3)}
        with pytest.raises(CheckpointKeyError, match=rf"mismatched keys: weight \({rows}, 2\) != \(3, 2\)"):
            load_state_strict(nn.Linear(2, 3), state, source="w.safetensors")
    with pytest.raises(CheckpointKeyError, match="missing keys: bias"):
        load_state_strict(nn.Linear(2, 3), {"weight": torch.zeros(3, 2)}, source="w.safetensors")


def test_pythons_cached_gaussian_comes_back_with_the_rng_state(tmp_path):
    """random.gauss() draws its normals in pairs and caches the second (the third element of
    random.getstate()); a resume must give the next gauss() of the uninterrupted run, not start a
    new pair. (The other tests draw random.random(), which never reads the cache.)"""
    model, optimizer = _model_and_optimizer(0)
    random.seed(7)
    random.gauss(0.0, 1.0)  # the pair's second normal is now cached
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(1), keep_last=1)
    expected = [random.gauss(0.0, 1.0), random.gauss(0.0, 1.0)]  # the cached one, then a fresh pair's first
    random.seed(8)
    random.gauss(0.0, 1.0)  # another stream and another cached normal in between
    ckpt.load_training_state(path, model, optimizer)
    assert [random.gauss(0.0, 1.0), random.gauss(0.0, 1.0)] == expected


def test_a_trainer_state_cannot_be_changed_once_made(tmp_path):
    """A TrainerState is the record of one checkpoint (the loop makes a new one for each save and
    hands the loaded one to the resume checks): frozen, so no holder can move its step or data
    position under another."""
    model, optimizer = _model_and_optimizer(0)
    path = ckpt.save_checkpoint(tmp_path, model, optimizer, _state(2), keep_last=1)
    loaded = ckpt.load_training_state(path, model, optimizer)
    for state in (_state(2), loaded):
        with pytest.raises(dataclasses.FrozenInstanceError):
            state.step = 5
    assert loaded == _state(2)


def test_a_weights_file_is_written_where_several_folders_are_still_missing(tmp_path):
    """save_weights_file makes every missing folder of its path (a fresh export directory), then the
    file loads back strictly."""
    torch.manual_seed(0)
    model = nn.Linear(3, 2)
    path = tmp_path / "export" / "nested" / "w.safetensors"  # neither folder exists yet
    save_weights_file(model, path)
    fresh = nn.Linear(3, 2)
    load_weights_file(fresh, path)
    assert torch.equal(fresh.weight, model.weight) and torch.equal(fresh.bias, model.bias)
