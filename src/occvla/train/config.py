"""Training configuration: one frozen, validated dataclass tree, loadable from YAML and saved
resolved beside every run.

The tree is TrainConfig -> OptimConfig, ParallelConfig. The model itself is named by a preset
(`model_preset`), whose architecture lives in `occvla.models.presets`; only training knobs live here,
plus the two model switches the paper ablates (Tables 4 and 5), which a run may override:
`occ_loss_weight` (lambda; 0 = no occupancy supervision) and `use_ego_history` (the planning head's
input), and a third of the planning head's, `use_visual` (whether it reads the pooled visual vector:
the control of issue 24's "the visual vector does measurable work"). `ModelOverrides.apply(model_config)` is the one place they reach a model config: on the
training side via `TrainConfig.model_overrides`, on the evaluation side via
`ModelOverrides.from_train_dict` on a checkpoint's trainer.json.

A YAML file and its `--set` overrides are read by `occvla.train.yaml_reader` (a key given twice, an alias
expansion past its bound refused) and become a TrainConfig through `occvla.config_validation.parse_config`
(pydantic, strict: an unknown or ill-typed field is refused by its dotted path); the values are checked by
each dataclass's `__post_init__`, so a config built in Python meets the same rules.
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from pathlib import Path
from typing import Annotated, Any

from pydantic import PlainValidator

from occvla.config_validation import (
    Float,
    NamedPairs,
    Number,
    OptionalPath,
    check_bool_fields,
    enum_member,
    finite_number,
    non_negative_int,
    optional_bool,
    optional_path,
    parse_config,
    positive_int,
    positive_number,
    require_enum,
    shown,
)
from occvla.data.dataset_options import OccMaskMode, TextTask
from occvla.models.config import OccVLAConfig
from occvla.models.presets import ModelPreset
from occvla.models.stage import Stage
from occvla.train.yaml_reader import load_yaml_file, load_yaml_text


class ParallelStrategy(enum.Enum):
    DDP = "ddp"  # replicate the model, all-reduce gradients (default)
    FSDP2 = "fsdp2"  # `fully_shard` every decoder layer, then the root (the 3 B scale)


class MetaActionSource(enum.Enum):
    """Where stage 3 takes the meta action fed to the planning head from."""

    PREDICTED = "predicted"  # what the trained VLM generates for each training frame (the paper)
    GROUND_TRUTH = "ground_truth"  # the labeller's meta action from the prepared split


def _stage(value: Any) -> Stage:
    """A YAML's `stage: 2` (an int), `'2'`, `vqvae` or a Stage."""
    if isinstance(value, Stage):
        return value
    try:
        return Stage.parse(str(value))
    except ValueError:
        raise ValueError(f"must be one of {', '.join(repr(s.value) for s in Stage)}, got {shown(value)}") from None


StageField = Annotated[Stage, PlainValidator(_stage)]


def _set(config: Any, name: str, value: Any) -> None:
    """Normalise a field of a frozen config in __post_init__ (e.g. an enum given by its value)."""
    object.__setattr__(config, name, value)


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up then cosine decay to `min_lr_ratio * lr`."""

    lr: Number = 1e-4
    weight_decay: Number = 0.01
    betas: tuple[Float, Float] = (0.9, 0.999)
    eps: Number = 1e-8
    grad_clip_norm: Number = 1.0  # 0 disables clipping
    warmup_steps: int = 10
    min_lr_ratio: Number = 0.1
    # Learning-rate multipliers per parameter group, by the group names the model's trainable-
    # parameter policy returns (e.g. ("planning_head", 2.0)). Unlisted groups keep the policy's
    # own scale (the VQ-VAE decoder's 0 in stage 2 is the policy's, not a config choice).
    group_lr_scale: Annotated[tuple[tuple[str, Float], ...], NamedPairs] = ()

    def __post_init__(self) -> None:
        owner = "OptimConfig"
        check_bool_fields(self)
        finite_number(owner, "lr", self.lr, 0.0, 1.0)
        finite_number(owner, "weight_decay", self.weight_decay, 0.0, 10.0)
        if len(self.betas) != 2:
            raise ValueError(f"{owner}.betas must be two numbers, got {shown(self.betas)}")
        for b in self.betas:
            finite_number(owner, "betas", b, 0.0, 1.0 - 1e-12)
        finite_number(owner, "eps", self.eps, 1e-20, 1.0)
        finite_number(owner, "grad_clip_norm", self.grad_clip_norm, 0.0, 1e6)
        non_negative_int(owner, "warmup_steps", self.warmup_steps)
        finite_number(owner, "min_lr_ratio", self.min_lr_ratio, 0.0, 1.0)
        for entry in self.group_lr_scale:
            if len(entry) != 2 or not isinstance(entry[0], str):
                raise ValueError(f"{owner}.group_lr_scale entries must be (group name, scale), got {shown(entry)}")
            finite_number(owner, f"group_lr_scale[{entry[0]}]", entry[1], 0.0, 1e3)

    def lr_scale_for(self, group: str, default: float) -> float:
        for name, scale in self.group_lr_scale:
            if name == group:
                return float(scale)
        return default


@dataclass(frozen=True)
class ParallelConfig:
    strategy: ParallelStrategy = ParallelStrategy.DDP
    # Both apply on CUDA only: the CPU path is fp32 without recomputation (exactness tests, demo).
    bf16_autocast: bool = True
    activation_checkpointing: bool = True
    # DDP needs this when a stage's trainable parameters are not all used by every forward.
    find_unused_parameters: bool = False

    def __post_init__(self) -> None:
        check_bool_fields(self)
        require_enum("ParallelConfig", "strategy", self.strategy, ParallelStrategy)


# The largest lambda accepted: L_occ is O(1) per voxel; beyond this the text loss would not matter.
MAX_OCC_LOSS_WEIGHT = 1e3


@dataclass(frozen=True)
class ModelOverrides:
    """The per-run model switches of the paper's ablations; None keeps the preset's value."""

    occ_loss_weight: Number | None = None  # lambda in L = L_text + lambda * L_occ
    use_ego_history: bool | None = None  # the planning head reads the 2 s ego history
    use_visual: bool | None = None  # the planning head reads the pooled visual vector

    def __post_init__(self) -> None:
        owner = "TrainConfig"  # the fields are TrainConfig's (and trainer.json's config)
        if self.occ_loss_weight is not None:
            finite_number(owner, "occ_loss_weight", self.occ_loss_weight, 0.0, MAX_OCC_LOSS_WEIGHT)
        optional_bool(owner, "use_ego_history", self.use_ego_history)
        optional_bool(owner, "use_visual", self.use_visual)

    @classmethod
    def from_train_dict(cls, train_config: dict[str, Any], where: str) -> ModelOverrides:
        """From a resolved TrainConfig dict (a run's config.json or a checkpoint's trainer.json); a
        dict written before the overrides existed has none of the keys and means the preset itself."""
        try:
            return cls(occ_loss_weight=train_config.get("occ_loss_weight"),
                       use_ego_history=train_config.get("use_ego_history"),
                       use_visual=train_config.get("use_visual"))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None

    def apply(self, model_config: OccVLAConfig) -> OccVLAConfig:
        if self.occ_loss_weight is not None:
            model_config = replace(model_config, occ_loss_weight=float(self.occ_loss_weight))
        if self.use_ego_history is not None:
            model_config = replace(model_config, planning=replace(model_config.planning,
                                                                  use_ego_history=self.use_ego_history))
        if self.use_visual is not None:
            model_config = replace(model_config, planning=replace(model_config.planning, use_visual=self.use_visual))
        return model_config


@dataclass(frozen=True)
class TrainConfig:
    stage: StageField
    model_preset: ModelPreset = ModelPreset.TINY  # a name ("tiny") is taken for its member
    global_batch_size: int = 8  # samples per optimizer step, whatever the process count
    micro_batch_size: int = 2  # samples per forward on one process
    max_steps: int = 100
    seed: int = 0
    optim: OptimConfig = field(default_factory=OptimConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)
    log_every: int = 1
    val_every: int = 0  # 0: validate only at the end
    val_batches: int = 2  # micro-batches per validation pass (per process); 0 turns validation off
    checkpoint_every: int = 50
    keep_last: int = 3
    num_workers: int = 0  # DataLoader worker processes
    occ_mask: OccMaskMode = OccMaskMode.CAMERA  # which Occ3D mask the occupancy loss sees (or its value)
    # The architecture, when not the preset's: a model config JSON (any checkpoint's config.json, or a
    # file in that form, e.g. a preset with other widths). A run with init_from takes its source's own
    # config.json instead, so this and init_from are exclusive.
    model_config: OptionalPath = None
    # Weights to start from: a checkpoint directory (or a run directory: its newest checkpoint).
    backbone_dir: OptionalPath = None  # a local Hugging Face PaliGemma2 directory (stage 1's start)
    init_from: OptionalPath = None  # the previous OccVLA stage (stages 2 and 3)
    vqvae_from: OptionalPath = None  # the trained scene VQ-VAE, whose decoder the occupancy head uses
    # Stage 2 only: an OccVLA checkpoint whose occupancy stream (queries, BEV encoding) and occupancy
    # projector start this run's, over init_from's VLM: a pretrained stream, as a base ships it (the
    # rest of that checkpoint is not read).
    occ_stream_from: OptionalPath = None
    meta_action_source: MetaActionSource = MetaActionSource.PREDICTED  # stage 3 only
    plan_cache_batch_size: int = 4  # frames per predict() call when filling the stage-3 cache
    # Text items per frame (TextTask members, or their values); empty = the stage's default (occvla_task.py).
    text_tasks: tuple[TextTask, ...] = ()
    # Training mixture: (task, times each of its items is listed per epoch), e.g. (("cot", 8),) to see a
    # frame's one chain of thought as often as its 8 questions together. Validation lists each item once.
    text_task_repeats: Annotated[tuple[tuple[TextTask, int], ...], NamedPairs] = ()
    max_text_length: int | None = None  # tokens incl. image tokens; None = the backbone's positions
    # Weight of the CoT's action words (cot.action_spans) in the training text loss (validation keeps
    # 1.0); DatasetConfig.cot_action_loss_weight. Why: configs/pretrain/README.md.
    cot_action_loss_weight: Number = 1.0
    # Model overrides (None = the preset's value); see ModelOverrides. Part of the model, so a run
    # initialised from another must agree on use_ego_history and use_visual unless it trains a fresh
    # planning head.
    occ_loss_weight: Number | None = None
    use_ego_history: bool | None = None
    use_visual: bool | None = None

    def __post_init__(self) -> None:
        owner = "TrainConfig"
        check_bool_fields(self)
        require_enum(owner, "stage", self.stage, Stage)
        for name in ("model_config", "backbone_dir", "init_from", "vqvae_from", "occ_stream_from"):
            optional_path(owner, name, getattr(self, name))
        _set(self, "model_preset", enum_member(owner, "model_preset", self.model_preset, ModelPreset))
        for name in ("global_batch_size", "micro_batch_size", "max_steps", "log_every",
                     "checkpoint_every", "keep_last", "plan_cache_batch_size"):
            positive_int(owner, name, getattr(self, name))
        for name in ("seed", "val_every", "val_batches", "num_workers"):
            non_negative_int(owner, name, getattr(self, name))
        if self.global_batch_size % self.micro_batch_size:
            raise ValueError(
                f"{owner}.global_batch_size ({self.global_batch_size}) must be a multiple of "
                f"micro_batch_size ({self.micro_batch_size})"
            )
        _set(self, "occ_mask", enum_member(owner, "occ_mask", self.occ_mask, OccMaskMode))
        _set(self, "text_tasks", tuple(enum_member(owner, f"text_tasks[{i}]", task, TextTask)
                                       for i, task in enumerate(self.text_tasks)))
        repeats = []
        for i, entry in enumerate(self.text_task_repeats):
            if len(entry) != 2:
                raise ValueError(f"{owner}.text_task_repeats[{i}] must be (task, times), got {shown(entry)}")
            task = enum_member(owner, f"text_task_repeats[{i}][0]", entry[0], TextTask)
            positive_int(owner, f"text_task_repeats[{task.value}]", entry[1])
            repeats.append((task, entry[1]))
        _set(self, "text_task_repeats", tuple(repeats))
        if self.max_text_length is not None:
            positive_int(owner, "max_text_length", self.max_text_length)
        positive_number(owner, "cot_action_loss_weight", self.cot_action_loss_weight)
        require_enum(owner, "meta_action_source", self.meta_action_source, MetaActionSource)
        ModelOverrides(self.occ_loss_weight, self.use_ego_history, self.use_visual)  # validates the three
        if self.stage is Stage.VQVAE:
            for name in ("backbone_dir", "vqvae_from"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{owner}.{name} is an OccVLA stage's start; a vqvae run starts from "
                                     f"init_from (a VQ-VAE run) or random weights, got {name}={getattr(self, name)}")
        if self.occ_stream_from is not None and self.stage is not Stage.JOINT_OCC_LANGUAGE:
            raise ValueError(f"{owner}.occ_stream_from starts stage 2's occupancy stream; stage {self.stage.value} "
                             f"does not train it, got occ_stream_from={self.occ_stream_from}")
        if self.model_config is not None and self.init_from is not None:
            raise ValueError(f"{owner}.model_config and init_from are exclusive: a run initialised from "
                             f"{self.init_from} has that checkpoint's architecture (its config.json)")

    @property
    def model_overrides(self) -> ModelOverrides:
        return ModelOverrides(occ_loss_weight=self.occ_loss_weight, use_ego_history=self.use_ego_history,
                              use_visual=self.use_visual)

    def accumulation_steps(self, world_size: int) -> int:
        """Micro-batches per process per optimizer step, so that the global batch is fixed."""
        per_step = self.micro_batch_size * world_size
        if self.global_batch_size % per_step:
            raise ValueError(
                f"TrainConfig.global_batch_size ({self.global_batch_size}) must be a multiple of "
                f"micro_batch_size x processes ({self.micro_batch_size} x {world_size} = {per_step})"
            )
        return self.global_batch_size // per_step


# --- YAML / dict round trip --------------------------------------------------------------------
# Enums are written as their values, tuples as lists; reading is `parse_config` (pydantic) by the field types.


def config_to_dict(config: Any) -> dict[str, Any]:
    def plain(value: Any) -> Any:
        if isinstance(value, enum.Enum):
            return value.value
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    assert is_dataclass(config)
    return plain(asdict(config))


def config_from_dict(data: dict[str, Any], where: str = "config") -> TrainConfig:
    """A TrainConfig from its dict form (a YAML file with its `--set` overrides, a run's config.json)."""
    return parse_config(TrainConfig, data, where)


def read_yaml_mapping(path: Path) -> dict[str, Any]:
    """A config file's mapping (`yaml_reader`: a duplicate key, an alias bomb, a huge file refused)."""
    path = Path(path)
    data = load_yaml_file(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of TrainConfig fields, got {type(data).__name__}")
    return data


def load_yaml_config(path: Path) -> TrainConfig:
    return config_from_dict(read_yaml_mapping(path), where=str(path))


def set_dotted(data: dict[str, Any], assignment: str) -> None:
    """Apply one `key.sub=value` override to a config dict; the value is parsed as YAML."""
    if "=" not in assignment:
        raise ValueError(f"override {shown(assignment)} must look like key=value (e.g. optim.lr=3e-4)")
    key, raw = assignment.split("=", 1)
    parts = key.strip().split(".")
    target = data
    for part in parts[:-1]:
        target = target.setdefault(part, {})
        if not isinstance(target, dict):
            raise ValueError(f"override {shown(assignment)}: {part!r} is not a nested config")
    target[parts[-1]] = load_yaml_text(raw, f"override {shown(key.strip())}")
