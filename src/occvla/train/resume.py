"""The run directory's rules for a training run: one writer at a time, where a run resumes from, and what
a resumed run must share with its checkpoint (or its numbers would mean nothing)."""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

import torch

from occvla.models.checkpoint import CHECKPOINTS_DIR, CheckpointError, list_checkpoints, resolve_checkpoint
from occvla.models.config_io import MODEL_CONFIG_FILE, read_model_config
from occvla.models.config_io import config_to_dict as config_to_dict_of_model
from occvla.output_dir import OutputBusyError, output_lock, remove_stale_temps_within
from occvla.train.config import TrainConfig, config_to_dict
from occvla.train.distributed import DistInfo, comm_device

TRAIN_COMMAND = "train"  # the name in the run directory's lock (occvla/output_dir.py)
# Config fields a resumed run must share with the checkpoint, or its numbers mean nothing.
# occ_loss_weight, use_ego_history and use_visual change what the model is (the ablation switches).
RESUME_MUST_MATCH = ("stage", "model_preset", "global_batch_size", "seed", "occ_loss_weight", "use_ego_history",
                     "use_visual")


def check_resume_compatible(saved: dict, config: TrainConfig, where: Path) -> None:
    current = config_to_dict(config)
    for key in RESUME_MUST_MATCH:
        if saved.get(key) != current[key]:
            raise CheckpointError(
                f"checkpoint {where} was written with {key}={saved.get(key)!r}, this run has {current[key]!r}"
            )


def check_same_architecture(checkpoint: Path, model_config) -> None:
    """The run being resumed must rebuild the architecture its checkpoint holds (its config.json)."""
    path = checkpoint / MODEL_CONFIG_FILE
    if not path.is_file():
        return  # written before checkpoints held their config; the weights still load strictly
    # Read back as a config (the fields it predates filled in: config_io.ADDED_FIELDS), so a checkpoint
    # written before a field existed is compared by what it means, not by its keys.
    saved, current = config_to_dict_of_model(read_model_config(path)), config_to_dict_of_model(model_config)
    differing = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
    if differing:
        raise CheckpointError(f"{path}: this run builds another model than the checkpoint holds "
                                   f"(differing: {', '.join(differing)})")


def find_resume_point(run_dir: Path, resume: str | None) -> Path | None:
    root = run_dir / CHECKPOINTS_DIR
    if resume is None:
        if list_checkpoints(root):
            raise CheckpointError(f"{run_dir} already holds checkpoints; pass --resume to continue it")
        return None
    if resume == "latest":
        return resolve_checkpoint(root) if list_checkpoints(root) else None
    return resolve_checkpoint(Path(resume))


@contextlib.contextmanager
def sole_writer(run_dir: Path, info: DistInfo):
    """Hold the run directory's lock (occvla/output_dir.py) for the whole run. Only rank 0 takes it: the
    other ranks write into the directory under rank 0's lead (their RNG files in its checkpoints), and
    each learns whether rank 0 got it, so a refused run stops on every rank at once."""
    with contextlib.ExitStack() as held:
        refusal = None
        if info.is_main:
            try:
                held.enter_context(output_lock(run_dir, TRAIN_COMMAND))
            except OutputBusyError as exc:
                refusal = exc
            else:
                _remove_dead_writers_temps(run_dir)
        if info.world_size > 1:
            refused = torch.tensor([refusal is not None], dtype=torch.int32, device=comm_device())
            torch.distributed.broadcast(refused, src=0)
            if refused.item() and refusal is None:
                refusal = OutputBusyError(f"{run_dir}: another writer holds it (rank 0's message names its PID)")
        if refusal is not None:
            raise refusal
        yield


def _remove_dead_writers_temps(run_dir: Path) -> None:
    remove_stale_temps_within(run_dir)  # e.g. .tokenizer.tmp-<pid>
    # A save killed midway leaves checkpoints/.tmp-step_N (checkpoint.py's name, no PID in it); with the
    # lock held no live writer of this run can own one.
    for tmp in sorted((run_dir / CHECKPOINTS_DIR).glob(".tmp-*")):
        shutil.rmtree(tmp, ignore_errors=True)
