"""What a report needs to know about a trained OccVLA, written into its checkpoint when it is saved.

`facts.json` holds the stage that wrote the checkpoint, its occupancy loss weight (lambda), whether
occupancy supervision (stage 2 with lambda > 0) is in the model's history, and its lineage: the stages
and checkpoints it was initialised from (`init_from`), newest first. The trainer knows all of it at save
time (its stage, its resolved model config and its init_from's own facts), so nothing reads other runs'
directories afterwards. A checkpoint from before facts were recorded falls back to the old crawl along
`init_from`, which needs every run of the lineage still in place.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from occvla.models.checkpoint import (
    CheckpointError,
    checkpoint_model_config,
    load_trainer_state,
    resolve_checkpoint,
)
from occvla.models.config import OccVLAConfig
from occvla.models.config_io import ModelConfigError
from occvla.models.stage import Stage

FACTS_FILE = "facts.json"
_FACTS_FORMAT = "occvla-facts-v1"
# Stage 2 (joint occupancy-language training) is where occupancy supervision enters the VLM.
_OCC_STAGE = Stage.JOINT_OCC_LANGUAGE.value
_MAX_LINEAGE = 16  # init_from hops the legacy crawl follows before giving up (a cycle is a corrupt run tree)


@dataclass(frozen=True)
class LineageLink:
    """One checkpoint a model was initialised from: its stage ("1", "2", "3"; None when not recorded)."""

    stage: str | None
    checkpoint: str


@dataclass(frozen=True)
class PolicyFacts:
    stage: str | None  # the stage that wrote the checkpoint (None: not written by `occvla train`)
    occ_loss_weight: float  # lambda of the model config the checkpoint holds
    occupancy_trained: bool | None  # occupancy supervision in its history; None when it cannot be known
    lineage: tuple[LineageLink, ...] = ()  # the checkpoints it was initialised from, newest first

    @property
    def stages(self) -> list[str | None]:
        """This checkpoint's stage, then those of its lineage, newest first."""
        return [self.stage, *(link.stage for link in self.lineage)]

    def to_json(self) -> str:
        return json.dumps({
            "format": _FACTS_FORMAT,
            "stage": self.stage,
            "occ_loss_weight": self.occ_loss_weight,
            "occupancy_trained": self.occupancy_trained,
            "lineage": [{"stage": link.stage, "checkpoint": link.checkpoint} for link in self.lineage],
        }, indent=1)

    @classmethod
    def from_json(cls, text: str, where: str) -> PolicyFacts:
        try:
            data = json.loads(text)
            if not isinstance(data, dict) or data.get("format") != _FACTS_FORMAT:
                raise ValueError(f"format must be {_FACTS_FORMAT!r}")
            facts = cls(
                stage=_optional_str(data["stage"]),
                occ_loss_weight=float(data["occ_loss_weight"]),
                occupancy_trained=_optional_bool(data["occupancy_trained"]),
                lineage=tuple(LineageLink(stage=_optional_str(link["stage"]), checkpoint=str(link["checkpoint"]))
                              for link in data["lineage"]),
            )
        except KeyError as exc:
            raise CheckpointError(f"{where}: lacks field {exc}") from None
        except (ValueError, TypeError) as exc:
            raise CheckpointError(f"{where} is malformed ({type(exc).__name__}: {exc})") from None
        return facts


def _optional_str(value: Any) -> str | None:
    if value is not None and not isinstance(value, str):
        raise TypeError(f"expected a string or null, got {value!r}")
    return value


def _optional_bool(value: Any) -> bool | None:
    if value is not None and not isinstance(value, bool):
        raise TypeError(f"expected true, false or null, got {value!r}")
    return value


def read_facts(checkpoint: Path) -> PolicyFacts | None:
    """The facts a checkpoint recorded; None when it was written before checkpoints recorded them."""
    path = Path(checkpoint) / FACTS_FILE
    if not path.is_file():
        return None
    return PolicyFacts.from_json(path.read_text(), str(path))


def facts_of(checkpoint: Path, model_config: OccVLAConfig | None = None) -> PolicyFacts:
    """A resolved checkpoint's facts: the recorded ones, else (an older checkpoint) crawled along init_from."""
    recorded = read_facts(checkpoint)
    if recorded is not None:
        return recorded
    config = model_config if model_config is not None else checkpoint_model_config(checkpoint)
    return crawled_facts(checkpoint, load_trainer_state(checkpoint).config, config)


def training_facts(stage: str, model_config: OccVLAConfig, init_from: str | Path | None) -> PolicyFacts:
    """The facts of a checkpoint a run of `stage` writes: its own lambda, and its init_from's facts."""
    lineage: tuple[LineageLink, ...] = ()
    occupancy: bool | None = False
    if init_from is not None:
        source = resolve_checkpoint(Path(init_from))
        parent = facts_of(source)
        lineage = (LineageLink(stage=parent.stage, checkpoint=str(source)), *parent.lineage)
        occupancy = parent.occupancy_trained
    if stage == _OCC_STAGE:
        # lambda is the stage-2 run's own: a later stage may override it without training with it.
        occupancy = model_config.occ_loss_weight > 0
    return PolicyFacts(stage=stage, occ_loss_weight=model_config.occ_loss_weight,
                       occupancy_trained=occupancy, lineage=lineage)


# --- Legacy: checkpoints without facts.json ---------------------------------------------------------


def _stage_of(train_config: dict) -> str | None:
    stage = train_config.get("stage")
    return None if stage is None else str(stage)


def crawled_facts(checkpoint: Path, train_config: dict, model_config: OccVLAConfig) -> PolicyFacts:
    """The facts of a checkpoint from before they were recorded, by reading every run along `init_from`
    (occupancy and lineage unknown when a link cannot be followed: a moved or deleted run)."""
    lineage = _crawl(train_config)
    if lineage is None:
        return PolicyFacts(stage=_stage_of(train_config), occ_loss_weight=model_config.occ_loss_weight,
                           occupancy_trained=None)
    occupancy: bool | None = False
    for config, source in lineage:
        if str(config.get("stage")) == _OCC_STAGE:
            try:
                occupancy = checkpoint_model_config(source or checkpoint).occ_loss_weight > 0
            except ModelConfigError:
                occupancy = None
            break
    links = tuple(LineageLink(stage=_stage_of(config), checkpoint=str(source)) for config, source in lineage[1:])
    return PolicyFacts(stage=_stage_of(train_config), occ_loss_weight=model_config.occ_loss_weight,
                       occupancy_trained=occupancy, lineage=links)


def _crawl(train_config: dict) -> list[tuple[dict, Path | None]] | None:
    """(trainer config, the checkpoint it initialised from) pairs along `init_from`, newest first."""
    found: list[tuple[dict, Path | None]] = []
    config: dict = train_config
    source: Path | None = None
    for _ in range(_MAX_LINEAGE):
        found.append((config, source))
        parent = config.get("init_from")
        if not parent:
            return found
        try:
            source = resolve_checkpoint(Path(parent))
            config = load_trainer_state(source).config
        except (CheckpointError, FileNotFoundError, OSError, ValueError):
            return None
    return None
