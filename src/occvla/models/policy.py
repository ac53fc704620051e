"""One boundary for a trained OccVLA: `OccVLAPolicy.save_pretrained` / `OccVLAPolicy.from_pretrained`.

A policy folder (a training checkpoint `<run>/checkpoints/step_N`, or any folder `save_pretrained`
wrote) holds everything needed to run the model without looking elsewhere:

  model.safetensors   the weights (occvla.models.checkpoint: strict keys, the tied lm_head stored once)
  config.json         the architecture (occvla.models.config_io), never re-derived from a preset name
  processor.json      the data layout the model expects: image size, image tokens per view, occupancy
                      grid, text length (what `dataset_config_for` derives)
  facts.json          stage, lambda, occupancy supervision in its history, lineage (policy_facts.py)
  trainer.json        step and the resolved training config
  tokenizer/          written by save_pretrained; a training checkpoint finds it at `<run>/tokenizer`
                      (or, for old runs, in the prepared split's `tokenizer/`)
  manifest.json       every file's size and SHA-256, checked before anything is read

Train (init_from, resume), eval, predict and the ablation read weights through the same reader and the
same strict loader; a corrupt, missing or mismatched file is a CheckpointError naming it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from occvla.atomic_write import dir_swapped_in
from occvla.data.dataset import DatasetConfig
from occvla.data.dataset_options import OccMaskMode, TextTask
from occvla.data.errors import DataFormatError
from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer
from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    MANIFEST_FILE,
    MODEL_FILE,
    TMP_PREFIX,
    TRAINER_FILE,
    CheckpointError,
    TrainerState,
    checkpoint_model_config,
    checkpoint_weights,
    fsync_write_text,
    load_state_strict,
    load_trainer_state,
    manifest_text,
    resolve_checkpoint,
    tied_safetensors,
    trainer_json,
)
from occvla.models.config import OccVLAConfig
from occvla.models.config_io import MODEL_CONFIG_FILE, config_to_json
from occvla.models.occvla import OccVLA
from occvla.models.policy_facts import FACTS_FILE, PolicyFacts, crawled_facts, read_facts, training_facts

PROCESSOR_FILE = "processor.json"
# A run directory is <run>/checkpoints/step_N: the run is two levels above a checkpoint.
_RUN_LEVELS_ABOVE_CHECKPOINT = 2


@dataclass(frozen=True)
class ProcessorSettings:
    """The data layout a model expects, derived from its config (and recorded as processor.json)."""

    image_size: int
    image_tokens_per_view: int
    occ_grid_xyz: tuple[int, int, int]
    max_text_length: int

    @classmethod
    def of(cls, config: OccVLAConfig) -> ProcessorSettings:
        bb = config.backbone
        return cls(image_size=bb.image_size, image_tokens_per_view=bb.tokens_per_view,
                   occ_grid_xyz=tuple(config.grid_xyz), max_text_length=bb.max_sequence_length)

    def dataset_config(self, tasks: tuple[TextTask, ...], occ_mask: str = "camera",
                       max_text_length: int | None = None) -> DatasetConfig:
        return DatasetConfig(
            image_size=self.image_size,
            image_tokens_per_view=self.image_tokens_per_view,
            occ_grid_xyz=self.occ_grid_xyz,
            occ_mask=OccMaskMode(occ_mask),
            tasks=tasks,
            max_text_length=self.max_text_length if max_text_length is None else max_text_length,
        )

    def to_json(self) -> str:
        return json.dumps({k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}, indent=1)


def dataset_config_for(config: OccVLAConfig, tasks: tuple[TextTask, ...], occ_mask: str = "camera",
                       max_text_length: int | None = None) -> DatasetConfig:
    """The data layout the model expects: its image size, image tokens per view and occupancy grid."""
    return ProcessorSettings.of(config).dataset_config(tasks, occ_mask, max_text_length)


def policy_files(config: OccVLAConfig, facts: PolicyFacts) -> dict[str, str]:
    """processor.json and facts.json of a checkpoint holding a model of `config` (file name -> text)."""
    return {PROCESSOR_FILE: ProcessorSettings.of(config).to_json(), FACTS_FILE: facts.to_json()}


def training_policy_files(stage: str, model_config: Any, init_from: str | Path | None) -> dict[str, str]:
    """What a run of `stage` writes beside each checkpoint's weights and config.json; nothing for a
    model that is not an OccVLA (the scene VQ-VAE is no policy)."""
    if not isinstance(model_config, OccVLAConfig):
        return {}
    return policy_files(model_config, training_facts(stage, model_config, init_from))


def _check_processor(checkpoint: Path, config: OccVLAConfig) -> None:
    path = checkpoint / PROCESSOR_FILE
    if path.is_file() and path.read_text() != ProcessorSettings.of(config).to_json():
        raise CheckpointError(f"{path}: the data layout it records does not match {MODEL_CONFIG_FILE}'s "
                              f"({ProcessorSettings.of(config)})")


def run_dir_of(checkpoint: Path) -> Path:
    checkpoint = Path(checkpoint)
    if checkpoint.parent.name == CHECKPOINTS_DIR:
        return checkpoint.parents[_RUN_LEVELS_ABOVE_CHECKPOINT - 1]
    return checkpoint.parent


def find_tokenizer_dir(checkpoint: Path, split_dir: Path | None) -> Path:
    """`<checkpoint>/tokenizer`, `<run>/tokenizer`, else `<split>/tokenizer`; an error naming them otherwise."""
    candidates = [Path(checkpoint) / TOKENIZER_DIRNAME, run_dir_of(checkpoint) / TOKENIZER_DIRNAME]
    if split_dir is not None:
        candidates.append(Path(split_dir) / TOKENIZER_DIRNAME)
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise DataFormatError(
        f"no tokenizer for checkpoint {checkpoint}: looked in {', '.join(str(c) for c in candidates)} "
        "(pass --split with the prepared split the model was trained on, or --tokenizer DIR)"
    )


def check_tokenizer_fits(config: OccVLAConfig, checkpoint: Path, tokenizer) -> OccVLAConfig:
    """`config`, the architecture `checkpoint` holds, once checked against the tokenizer it is used with."""
    try:
        config.backbone.check_tokenizer(tokenizer, f"checkpoint {Path(checkpoint) / MODEL_CONFIG_FILE}")
    except ValueError as exc:
        raise DataFormatError(str(exc)) from None
    return config


@dataclass
class OccVLAPolicy:
    model: OccVLA
    tokenizer: Any
    checkpoint: Path  # the resolved checkpoint directory
    step: int
    train_config: dict  # the resolved TrainConfig the checkpoint was written with (plain dict)
    recorded_facts: PolicyFacts | None = None  # facts.json; None for a checkpoint from before it

    @property
    def config(self) -> OccVLAConfig:
        return self.model.config

    @property
    def processor(self) -> ProcessorSettings:
        return ProcessorSettings.of(self.config)

    @property
    def facts(self) -> PolicyFacts:
        """The recorded facts; for an older checkpoint, crawled along init_from (each time asked)."""
        if self.recorded_facts is not None:
            return self.recorded_facts
        return crawled_facts(self.checkpoint, self.train_config, self.config)

    @classmethod
    def from_pretrained(cls, path: Path, split_dir: Path | None = None, tokenizer_dir: Path | None = None,
                        device: torch.device | str = "cpu") -> OccVLAPolicy:
        """A policy folder, run directory or checkpoints root -> the policy in eval mode on `device`."""
        resolved = resolve_checkpoint(Path(path))
        # The architecture first: a VQ-VAE run (or one from before config.json) is refused as what it is,
        # not as a run without a tokenizer.
        config = checkpoint_model_config(resolved)
        state = load_trainer_state(resolved)
        facts = read_facts(resolved)
        _check_processor(resolved, config)
        tokenizer = load_tokenizer(tokenizer_dir or find_tokenizer_dir(resolved, split_dir))
        model = OccVLA(check_tokenizer_fits(config, resolved, tokenizer))
        load_state_strict(model, checkpoint_weights(resolved), source=str(resolved / MODEL_FILE))
        model.attach_tokenizer(tokenizer)
        model.to(device).eval()
        return cls(model=model, tokenizer=tokenizer, checkpoint=resolved, step=state.step,
                   train_config=state.config, recorded_facts=facts)

    def save_pretrained(self, directory: Path) -> Path:
        """Write the policy folder `directory` atomically (into `.tmp-<name>`, renamed when complete;
        an existing folder of that name is replaced whole). Returns `directory`."""
        directory = Path(directory)
        with dir_swapped_in(directory, tmp=directory.parent / f"{TMP_PREFIX}{directory.name}",
                            old=directory.parent / f"{TMP_PREFIX}replaced-{directory.name}") as tmp:
            tensors, metadata = tied_safetensors(self.model.state_dict())
            save_file(tensors, str(tmp / MODEL_FILE), metadata=metadata)
            files = {MODEL_CONFIG_FILE: config_to_json(self.config), **policy_files(self.config, self.facts),
                     TRAINER_FILE: trainer_json(TrainerState(step=self.step, samples_seen=0, world_size=1,
                                                             schedule={}, config=self.train_config))}
            for name, text in files.items():
                fsync_write_text(tmp / name, text)
            self.tokenizer.save_pretrained(str(tmp / TOKENIZER_DIRNAME))
            fsync_write_text(tmp / MANIFEST_FILE, manifest_text(tmp, self.step))
        return directory
