"""Training checkpoints: what the trainer adds to the checkpoint file format (occvla.models.checkpoint):
the optimizer (`optimizer.safetensors` tensors keyed "<param name>::<state key>", `optimizer.json` param
groups, params named, not numbered), `rng_rank00000.json ...` (python / numpy / torch generator states, one
per rank), the atomic save and the resume.

Everything is written into `.tmp-step_XXXXXXXX/` and renamed into place only when complete, so a
run killed while saving leaves a `.tmp-` directory that is never mistaken for a checkpoint; the manifest
(every file's size and SHA-256) is written last. Gathering uses torch.distributed.checkpoint's
`get_*_state_dict` so the same code serves one process, DDP and FSDP2; all ranks must call
`save_checkpoint` / `load_training_state` together. The file-format names (CheckpointError,
resolve_checkpoint, load_model_weights, ...) are imported from occvla.models.checkpoint, not from here.
"""

from __future__ import annotations

import errno
import json
import random
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)

from occvla.atomic_write import swap_dir_in
from occvla.models.checkpoint import (
    MANIFEST_FILE,
    MODEL_FILE,
    OPTIM_JSON_FILE,
    OPTIM_TENSORS_FILE,
    TMP_PREFIX,
    TRAINER_FILE,
    CheckpointError,
    TrainerState,
    list_checkpoints,
    load_trainer_state,
    manifest_text,
    read_weights,
    step_dir_name,
    tied_safetensors,
    trainer_json,
    verify_checkpoint,
)
from occvla.models.checkpoint import fsync_write_text as _fsync_write_text
from occvla.models.config_io import MODEL_CONFIG_FILE

_KEY_SEP = "::"
_MIB = 1 << 20


def rng_file_name(rank: int) -> str:
    return f"rng_rank{rank:05d}.json"


def _rank() -> int:
    return dist.get_rank() if dist.is_initialized() else 0


def _barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


# --- RNG ----------------------------------------------------------------------------------------


def capture_rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "torch_cpu": torch.get_rng_state().tolist(),
    }
    if torch.cuda.is_available():
        state["torch_cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.tensor(state["torch_cpu"], dtype=torch.uint8))
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["torch_cuda"]])


# --- Optimizer state flattening -------------------------------------------------------------------


def _flatten_optimizer(osd: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for param_name, entries in osd["state"].items():
        for key, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{param_name}{_KEY_SEP}{key}"] = value.detach().cpu().contiguous().clone()
            else:
                scalars.setdefault(param_name, {})[key] = value
    groups = []
    for group in osd["param_groups"]:
        plain = {k: (list(v) if isinstance(v, tuple) else v) for k, v in group.items()}
        groups.append(plain)
    return tensors, {"param_groups": groups, "scalar_state": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[str, dict[str, Any]] = {}
    for flat_key, value in tensors.items():
        param_name, key = flat_key.rsplit(_KEY_SEP, 1)
        state.setdefault(param_name, {})[key] = value
    for param_name, entries in meta["scalar_state"].items():
        state.setdefault(param_name, {}).update(entries)
    groups = []
    for group in meta["param_groups"]:
        group = dict(group)
        if "betas" in group:
            group["betas"] = tuple(group["betas"])
        groups.append(group)
    return {"state": state, "param_groups": groups}


# --- Save / load ----------------------------------------------------------------------------------


def save_checkpoint(
    root: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    state: TrainerState,
    keep_last: int,
    model_config_json: str | None = None,
    extra_files: Mapping[str, str] | None = None,
) -> Path:
    """Collective: every rank calls it. Returns the committed directory. `model_config_json` (the
    model's config.json text) and `extra_files` (file name -> text: a policy's processor.json and
    facts.json, occvla.models.policy.policy_files) are written beside the weights, covered by the manifest."""
    root = Path(root)
    rank = _rank()
    final = root / step_dir_name(state.step)
    tmp = root / f"{TMP_PREFIX}{final.name}"
    if rank == 0:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    _barrier()
    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    model_sd = get_model_state_dict(model, options=options)
    optim_sd = get_optimizer_state_dict(model, optimizer, options=options)
    needed = 0
    try:
        if rank == 0:
            tensors, tied_metadata = tied_safetensors(model_sd)
            optim_tensors, optim_meta = _flatten_optimizer(optim_sd)
            needed = sum(t.numel() * t.element_size() for t in (*tensors.values(), *optim_tensors.values()))
            save_file(tensors, str(tmp / MODEL_FILE), metadata=tied_metadata)
            save_file(optim_tensors, str(tmp / OPTIM_TENSORS_FILE))
            _fsync_write_text(tmp / OPTIM_JSON_FILE, json.dumps(optim_meta))
            _fsync_write_text(tmp / TRAINER_FILE, trainer_json(state))
            if model_config_json is not None:
                _fsync_write_text(tmp / MODEL_CONFIG_FILE, model_config_json)
            for name, text in (extra_files or {}).items():
                _fsync_write_text(tmp / name, text)
        _fsync_write_text(tmp / rng_file_name(rank), json.dumps(capture_rng_state()))
    except (OSError, SafetensorError) as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _save_failed(final, exc, needed) from exc
    _barrier()
    if rank == 0:
        try:
            _fsync_write_text(tmp / MANIFEST_FILE, manifest_text(tmp, state.step))
        except OSError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            raise _save_failed(final, exc, needed) from exc
        # Re-saving a step after a resume: the new one replaces it whole.
        swap_dir_in(tmp, final, old=root / f"{TMP_PREFIX}replaced-{final.name}")
        for _, old in list_checkpoints(root)[:-keep_last]:
            shutil.rmtree(old)
    _barrier()
    return final


def _is_disk_full(exc: BaseException) -> bool:
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    # safetensors reports the OS error in its message: "IoError(Os { code: 28, kind: StorageFull, ... })"
    return any(sign in str(exc) for sign in ("StorageFull", "No space left", "code: 28,"))


def _save_failed(final: Path, exc: BaseException, needed_bytes: int) -> CheckpointError:
    kept = "the partial save was removed; the checkpoints before it are intact"
    if not _is_disk_full(exc):
        return CheckpointError(f"checkpoint {final}: the save failed ({exc}); {kept}")
    free = shutil.disk_usage(final.parent).free
    return CheckpointError(
        f"checkpoint {final}: no space left on the device: the checkpoint needs about "
        f"{needed_bytes / _MIB:.1f} MiB and {free / _MIB:.1f} MiB are free in {final.parent}; {kept}. "
        "Free space (or lower keep_last), then continue with --resume"
    )


def load_training_state(path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> TrainerState:
    """Collective: restore weights, optimizer and this rank's RNG from a verified checkpoint.

    Rank 0 reads the tensors and broadcasts them (FSDP2 ranks keep only their shard), so host
    memory holds one full copy per node rather than one per process."""
    path = Path(path)
    manifest = verify_checkpoint(path)
    if OPTIM_TENSORS_FILE not in manifest["files"]:
        # A released model's checkpoint (a base's VQ-VAE) holds weights only: a start, not a run.
        raise CheckpointError(f"checkpoint {path} holds weights only (no optimizer or RNG state), so it cannot "
                              f"be resumed; start a new run from it with --set init_from={path}")
    rank = _rank()
    world = dist.get_world_size() if dist.is_initialized() else 1
    distributed = dist.is_initialized()
    model_sd: dict[str, torch.Tensor] = {}
    optim_sd: dict[str, Any] = {}
    if rank == 0 or not distributed:
        model_sd = read_weights(path / MODEL_FILE)
        optim_sd = _unflatten_optimizer(
            load_file(str(path / OPTIM_TENSORS_FILE)), json.loads((path / OPTIM_JSON_FILE).read_text())
        )
    options = StateDictOptions(full_state_dict=True, broadcast_from_rank0=distributed, strict=True)
    set_model_state_dict(model, model_sd, options=options)
    set_optimizer_state_dict(model, optimizer, optim_sd, options=options)
    state = load_trainer_state(path)
    rng_path = path / rng_file_name(rank)
    if state.world_size == world:
        if not rng_path.is_file():
            raise CheckpointError(f"checkpoint {path} is incomplete: {rng_path.name} is missing")
        restore_rng_state(json.loads(rng_path.read_text()))
    # A different process count cannot reproduce the old per-rank streams; the caller reseeds.
    return state
