"""Loading a trained OccVLA for inference: thin names over `occvla.models.policy.OccVLAPolicy`.

`load_trained_model` is `OccVLAPolicy.from_pretrained` (a run directory, checkpoints root or step
directory, plus the tokenizer the model was trained with: `<checkpoint>/tokenizer`, `<run>/tokenizer`,
else the prepared split's `tokenizer/`); `TrainedModel` is the policy. Whether occupancy supervision is
in a model's history is one of the facts its checkpoint recorded when it was saved.
"""

from __future__ import annotations

from pathlib import Path

import torch

from occvla.models.checkpoint import CHECKPOINTS_DIR, TrainerState
from occvla.models.config_io import config_to_json
from occvla.models.occvla import OccVLA
from occvla.models.policy import (  # noqa: F401  (re-exported: eval, predict and the experiments use them from here)
    OccVLAPolicy,
    check_tokenizer_fits,
    dataset_config_for,
    find_tokenizer_dir,
    policy_files,
    run_dir_of,
)
from occvla.models.policy_facts import PolicyFacts
from occvla.train.checkpoint import save_checkpoint

TrainedModel = OccVLAPolicy


def load_trained_model(
    checkpoint: Path,
    split_dir: Path | None = None,
    tokenizer_dir: Path | None = None,
    device: torch.device | str = "cpu",
) -> TrainedModel:
    """A run directory, checkpoints root or step directory -> the model in eval mode on `device`."""
    return OccVLAPolicy.from_pretrained(checkpoint, split_dir=split_dir, tokenizer_dir=tokenizer_dir, device=device)


def save_inference_checkpoint(model: OccVLA, run_dir: Path, model_preset: str, step: int = 0,
                              note: str = "not trained by occvla train") -> Path:
    """Write `model` as a checkpoint `load_trained_model` (and `occvla eval` / `predict`) reads, in the
    trainer's format (manifest, SHA-256, atomic rename) with an empty optimizer state: e.g. a stock
    PaliGemma2 wrapped in fresh heads, to evaluate it before any training."""
    optimizer = torch.optim.SGD([p for p in model.parameters()], lr=0.0)  # no state: nothing to resume
    state = TrainerState(step=step, samples_seen=0, world_size=1, schedule={},
                         config={"model_preset": model_preset, "note": note})
    facts = PolicyFacts(stage=None, occ_loss_weight=model.config.occ_loss_weight, occupancy_trained=False)
    return save_checkpoint(Path(run_dir) / CHECKPOINTS_DIR, model, optimizer, state, keep_last=1,
                           model_config_json=config_to_json(model.config),
                           extra_files=policy_files(model.config, facts))


def trained_with_occupancy(trained: TrainedModel) -> bool | None:
    """Whether occupancy supervision (stage 2 with lambda > 0) is in the model's history; None if unknown
    (a checkpoint from before facts were recorded, whose init_from runs moved or were deleted)."""
    return trained.facts.occupancy_trained

