"""The checkpoint file format of OccVLA: safetensors weights and JSON, never pickles, read with exact key
accounting. One reader and one writer of weights (the tied lm_head handled here only) and one error type.

Layout of one checkpoint directory (`<run>/checkpoints/step_00000040/`, or an `OccVLAPolicy` folder):

  model.safetensors       full (unsharded) model state dict, HF parameter names kept; tensors that share
                          memory (PaliGemma's lm_head and token embedding) stored once, the other names
                          listed in the file's metadata
  config.json             the model's resolved config (occvla.models.config_io)
  processor.json          the data layout the model expects (occvla.models.policy)
  facts.json              what a report needs: stage, lambda, occupancy in its history, lineage
  trainer.json            step, data position, schedule, world size, resolved training config
  optimizer.*, rng_*      the trainer's resume state (occvla.train.checkpoint)
  manifest.json           written last: every file's size and SHA-256

Loading checks the manifest first and refuses a corrupt or incomplete checkpoint naming the file. Writing
a training checkpoint (and resuming it) is the trainer's, occvla.train.checkpoint; this file is what
inference, stage hand-offs and the trainer share.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from occvla.atomic_write import unique_temp, write_file_atomic
from occvla.models.config import OccVLAConfig
from occvla.models.config_io import MODEL_CONFIG_FILE, ModelConfigError, read_model_config
from occvla.models.vqvae_config import VQVAEConfig

FORMAT = "occvla-checkpoint-v1"
MODEL_FILE = "model.safetensors"
OPTIM_TENSORS_FILE = "optimizer.safetensors"
OPTIM_JSON_FILE = "optimizer.json"
TRAINER_FILE = "trainer.json"
MANIFEST_FILE = "manifest.json"
CHECKPOINTS_DIR = "checkpoints"
TMP_PREFIX = ".tmp-"
STEP_DIR = re.compile(r"^step_(\d{8})$")
_HASH_CHUNK = 1 << 22
# Elements per finiteness test: bounds the temporary bool mask (the 3B token embedding is 593M elements).
_FINITE_CHUNK = 1 << 24
_NAMES_SHOWN = 5
_TIED_KEY = "tied_aliases"
# PaliGemma ties lm_head to the token embedding: a module's key accounting leaves the alias out.
TIED_ALIASES = ("backbone.lm_head.weight",)
# SceneVQVAE's state-dict prefix of the decoder that the occupancy head reuses.
VQVAE_DECODER_PREFIX = "decoder."


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, incomplete, corrupt or incompatible."""


class CheckpointKeyError(CheckpointError, ValueError):
    """A checkpoint whose keys do not match the model exactly (names the offending keys). A ValueError
    as well, as it always was."""


@dataclass(frozen=True)
class TrainerState:
    step: int  # optimizer steps completed
    samples_seen: int  # global samples consumed (the data position)
    world_size: int
    schedule: dict[str, Any]
    config: dict[str, Any]


def step_dir_name(step: int) -> str:
    return f"step_{step:08d}"


# --- Files ----------------------------------------------------------------------------------------


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def fsync_write_text(path: Path, text: str) -> None:
    with path.open("w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def manifest_text(directory: Path, step: int) -> str:
    """The manifest.json of `directory`'s files (each fsynced first); sub-folders (a policy's tokenizer/)
    are not in it."""
    files = {}
    for file in sorted(Path(directory).iterdir()):
        if not file.is_file():
            continue
        with file.open("rb") as f:
            os.fsync(f.fileno())
        files[file.name] = {"bytes": file.stat().st_size, "sha256": sha256_of(file)}
    return json.dumps({"format": FORMAT, "step": step, "files": files}, indent=1)


def trainer_json(state: TrainerState) -> str:
    trainer = {
        "step": state.step,
        "samples_seen": state.samples_seen,
        "world_size": state.world_size,
        "schedule": state.schedule,
        "config": state.config,
    }
    return json.dumps(trainer, indent=1)


def verify_checkpoint(path: Path) -> dict[str, Any]:
    """Check a checkpoint directory against its manifest; returns the manifest or raises."""
    path = Path(path)
    manifest_path = path / MANIFEST_FILE
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {path} does not exist or is not a directory")
    if not manifest_path.is_file():
        raise CheckpointError(f"checkpoint {path} is incomplete: {MANIFEST_FILE} is missing (the save never finished)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise CheckpointError(f"checkpoint {path}: {MANIFEST_FILE} is not valid JSON ({exc})") from exc
    if not isinstance(manifest, dict):
        raise CheckpointError(f"checkpoint {path} is corrupt: {MANIFEST_FILE} must be a JSON object, "
                              f"it holds a {type(manifest).__name__}")
    if manifest.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    files = manifest.get("files")
    if not isinstance(files, dict) or not {MODEL_FILE, TRAINER_FILE} <= set(files):
        raise CheckpointError(f"checkpoint {path} is corrupt: {MANIFEST_FILE} field 'files' must map every file "
                              f"({MODEL_FILE}, {TRAINER_FILE}, ...) to its bytes and sha256, got {str(files)[:200]}")
    for name, entry in files.items():
        plain_name = isinstance(name, str) and "/" not in name and not name.startswith(".")
        if not (plain_name and isinstance(entry, dict) and isinstance(entry.get("bytes"), int)
                and isinstance(entry.get("sha256"), str)):
            raise CheckpointError(f"checkpoint {path} is corrupt: {MANIFEST_FILE} field 'files' entry {name!r} must "
                                  f"be a file name with {{'bytes': int, 'sha256': str}}, got {str(entry)[:200]}")
        file = path / name
        if not file.is_file():
            raise CheckpointError(f"checkpoint {path} is incomplete: {name} is missing")
        size = file.stat().st_size
        if size != entry["bytes"]:
            raise CheckpointError(f"checkpoint {path} is corrupt: {name} has {size} bytes, manifest says {entry['bytes']}")
        if sha256_of(file) != entry["sha256"]:
            raise CheckpointError(f"checkpoint {path} is corrupt: {name} does not match its SHA-256 in {MANIFEST_FILE}")
    return manifest


def list_checkpoints(root: Path) -> list[tuple[int, Path]]:
    """Committed checkpoint directories under `root`, oldest first (`.tmp-` ones never count)."""
    if not Path(root).is_dir():
        return []
    found = []
    for child in Path(root).iterdir():
        match = STEP_DIR.match(child.name)
        if match and child.is_dir():
            found.append((int(match.group(1)), child))
    return sorted(found)


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint directory, a checkpoints root or a run directory -> its newest checkpoint.

    The newest committed checkpoint must verify; if it does not, this refuses rather than silently
    training from an older one (name the older directory explicitly to use it)."""
    path = Path(path)
    if (path / MANIFEST_FILE).is_file() or STEP_DIR.match(path.name):
        verify_checkpoint(path)
        return path
    root = path / CHECKPOINTS_DIR if (path / CHECKPOINTS_DIR).is_dir() else path
    found = list_checkpoints(root)
    if not found:
        raise CheckpointError(f"no complete checkpoint under {root}")
    newest = found[-1][1]
    try:
        verify_checkpoint(newest)
    except CheckpointError as exc:
        # Worded for every caller (resume, init_from, eval, predict): none of them silently takes an older one.
        instead = (f"rather than silently replaced: an older one is {found[-2][1]} (pass that directory to use it)"
                   if len(found) > 1 else f"and {root} holds no older checkpoint")
        raise CheckpointError(f"{exc}. It is the newest checkpoint of {root}; it is refused {instead}") from exc
    return newest


def load_trainer_state(path: Path) -> TrainerState:
    file = Path(path) / TRAINER_FILE
    try:
        data = json.loads(file.read_text())
        state = TrainerState(
            step=int(data["step"]),
            samples_seen=int(data["samples_seen"]),
            world_size=int(data["world_size"]),
            schedule=data["schedule"],
            config=data["config"],
        )
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint {path} is incomplete: {TRAINER_FILE} is missing") from exc
    except KeyError as exc:
        raise CheckpointError(f"checkpoint {path}: {file} lacks field {exc}") from exc
    except (ValueError, TypeError) as exc:  # JSONDecodeError, int("x"), data not an object
        raise CheckpointError(f"checkpoint {path}: {file} is malformed ({type(exc).__name__}: {exc})") from exc
    if not (isinstance(state.schedule, dict) and isinstance(state.config, dict)):
        raise CheckpointError(f"checkpoint {path}: {file} fields 'schedule' and 'config' must be objects")
    return state


def checkpoint_model_config(checkpoint: Path) -> OccVLAConfig:
    """The OccVLA architecture a (resolved) checkpoint directory holds, from its config.json."""
    path = Path(checkpoint) / MODEL_CONFIG_FILE
    if not path.is_file():
        raise ModelConfigError(
            f"{path} is missing: checkpoint {checkpoint} was written before checkpoints recorded their model "
            "config, so its architecture is unknown (retrain it; occvla never guesses it from a preset name)"
        )
    config = read_model_config(path)
    if isinstance(config, VQVAEConfig):
        raise ModelConfigError(
            f"checkpoint {checkpoint}: this is a VQ-VAE run, not an OccVLA checkpoint ({path} holds a scene "
            "VQ-VAE); give the run of an OccVLA stage (1, 2 or 3); a VQ-VAE run is what vqvae_from takes"
        )
    return config


# --- Weights --------------------------------------------------------------------------------------
# safetensors refuses tensors that share memory (PaliGemma ties lm_head to the token embedding): each
# shared tensor is stored once and its other names are listed in the file's metadata.


def tied_safetensors(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) to pass to safetensors' save_file: each shared tensor once, on CPU."""
    first_by_storage: dict[tuple[int, int, tuple[int, ...]], str] = {}
    tensors: dict[str, torch.Tensor] = {}
    tied: dict[str, str] = {}
    for name, value in state.items():
        value = value.detach().cpu()
        key = (value.untyped_storage().data_ptr(), value.storage_offset(), tuple(value.shape))
        if key in first_by_storage:
            tied[name] = first_by_storage[key]
        else:
            first_by_storage[key] = name
            tensors[name] = value.contiguous()
    return tensors, {_TIED_KEY: json.dumps(tied)}


def read_weights(path: Path) -> dict[str, torch.Tensor]:
    """A safetensors file's state dict on CPU, every tied name present again."""
    tensors = load_file(str(path))
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata() or {}
    for alias, source in json.loads(metadata.get(_TIED_KEY, "{}")).items():
        tensors[alias] = tensors[source]
    return tensors


def non_finite_tensors(tensors: Mapping[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors holding a NaN or an infinity, sorted."""
    bad = []
    for name, value in tensors.items():
        if value.is_floating_point() and not all(
            bool(torch.isfinite(chunk).all()) for chunk in value.reshape(-1).split(_FINITE_CHUNK)
        ):
            bad.append(name)
    return sorted(bad)


def checkpoint_weights(checkpoint: Path) -> dict[str, torch.Tensor]:
    """The model state dict of a checkpoint directory already resolved and verified, every tensor finite.

    A NaN weight (its SHA-256 matches: it was saved so) would otherwise surface only as a non-finite
    output, blamed on the inputs; it is refused here, naming the tensors, for every reader (eval,
    predict, init_from, vqvae_from)."""
    path = Path(checkpoint) / MODEL_FILE
    try:
        tensors = read_weights(path)
    except SafetensorError as exc:
        raise CheckpointError(f"checkpoint {checkpoint}: {MODEL_FILE} unreadable ({exc})") from exc
    bad = non_finite_tensors({k: v for k, v in tensors.items() if k not in TIED_ALIASES})
    if bad:
        more = f" (and {len(bad) - _NAMES_SHOWN} more)" if len(bad) > _NAMES_SHOWN else ""
        raise CheckpointError(f"{path}: non-finite values (NaN or inf) in tensor(s) {', '.join(bad[:_NAMES_SHOWN])}"
                              f"{more}: the weights are unusable (a diverged or corrupted run)")
    return tensors


def load_model_weights(path: Path) -> dict[str, torch.Tensor]:
    """The model state dict of a checkpoint (a step directory or a run; verified first), on CPU."""
    return checkpoint_weights(resolve_checkpoint(Path(path)))


def load_state_strict(module: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """load_state_dict that names every missing, unexpected or wrongly shaped key before touching weights."""
    expected = {k: v for k, v in module.state_dict().items() if k not in TIED_ALIASES}
    given = {k: v for k, v in state.items() if k not in TIED_ALIASES}
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    mismatched = sorted(
        f"{k} {tuple(given[k].shape)} != {tuple(expected[k].shape)}"
        for k in set(given) & set(expected)
        if given[k].shape != expected[k].shape
    )
    if missing or unexpected or mismatched:
        parts = [
            f"{kind} keys: {', '.join(keys)}"
            for kind, keys in (("missing", missing), ("unexpected", unexpected), ("mismatched", mismatched))
            if keys
        ]
        raise CheckpointKeyError(f"{source}: " + "; ".join(parts))
    module.load_state_dict(given, strict=False)  # every non-alias key is present: verified above


def save_weights_file(module: nn.Module, path: str | Path) -> None:
    """All weights to one safetensors file, atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors, metadata = tied_safetensors(module.state_dict())
    write_file_atomic(path, lambda tmp: save_file(tensors, str(tmp), metadata=metadata),
                      tmp=unique_temp(path, ".tmp"))


def load_weights_file(module: nn.Module, path: str | Path) -> None:
    """A safetensors file (save_weights_file's) into `module`, strictly."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no weights file at {path}")
    load_state_strict(module, read_weights(path), source=str(path))


def load_vqvae_decoder(
    occ_head_decoder: nn.Module, vqvae_state: Mapping[str, torch.Tensor], source: str
) -> None:
    """Put a trained SceneVQVAE's decoder (keys `decoder.*`; encoder and codebook ignored) into the
    occupancy head's decoder, every decoder key accounted for."""
    decoder_state = {
        k[len(VQVAE_DECODER_PREFIX) :]: v
        for k, v in vqvae_state.items()
        if k.startswith(VQVAE_DECODER_PREFIX)
    }
    if not decoder_state:
        raise CheckpointKeyError(f"{source}: no '{VQVAE_DECODER_PREFIX}*' keys: not a SceneVQVAE state dict")
    load_state_strict(occ_head_decoder, decoder_state, source=f"{source} (VQ-VAE decoder)")
