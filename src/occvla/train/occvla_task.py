"""Stages 1-3 of OccVLA on a prepared data directory (`<data>/train`, optional `<data>/val`).

  stage 1  driving-domain VLM fine-tuning: text loss on CoT, QA and scene descriptions
  stage 2  L = L_text + lambda * L_occ; the VQ-VAE decoder sits in the graph at learning rate 0
  stage 3  the planning head (its waypoint loss on 6 waypoints) on the meta actions the VLM predicts,
           with those and the VLM's pooled visual vectors cached once (the VLM is frozen)

Which parameters train, and the decoder's lr 0, come from `occvla.models.trainable.configure_stage`
(decided there and nowhere else); this file only wires data, weights and metrics to the loop.
Starting weights: `backbone_dir` (a local PaliGemma2 directory), `init_from` (a previous stage's
checkpoint or run) and `vqvae_from` (the stage-0 VQ-VAE, whose decoder goes into the occupancy head).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn
from transformers.models.gemma2.modeling_gemma2 import Gemma2MLP
from transformers.models.siglip.modeling_siglip import SiglipEncoderLayer

from occvla.atomic_write import dir_swapped_in, hidden_temp
from occvla.data.batch import DrivingBatch
from occvla.data.dataset import DatasetConfig, DrivingDataset
from occvla.data.dataset_options import OccMaskMode, TextTask
from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer
from occvla.metrics.meta_action import MetaActionAccuracyMetric
from occvla.metrics.occupancy import OccupancyMetric
from occvla.metrics.planning import PlanningL2Metric
from occvla.metrics.scalars import to_scalars
from occvla.models.checkpoint import (
    MODEL_FILE,
    TRAINER_FILE,
    load_model_weights,
    load_state_strict,
    load_trainer_state,
    load_vqvae_decoder,
    resolve_checkpoint,
)
from occvla.models.config import OccVLAConfig, PlanningMetaSource
from occvla.models.config_io import MODEL_CONFIG_FILE, ModelConfigError, read_model_config
from occvla.models.occvla import OccVLA
from occvla.models.outputs import LossOutput
from occvla.models.stage import Stage
from occvla.models.trainable import configure_stage
from occvla.models.vqvae_config import VQVAEConfig
from occvla.train import plan_cache
from occvla.train.architecture import resolve_model_config
from occvla.train.config import MetaActionSource, TrainConfig
from occvla.train.distributed import DistInfo
from occvla.train.occ_stream_init import load_occupancy_stream
from occvla.train.splits import locate_splits
from occvla.train.task import ParamGroup, StageTask

# Stage 3 trains on one item per frame (its CoT row carries the meta action being planned from).
_DEFAULT_TASKS = {
    Stage.DRIVING_FINETUNE: ("cot", "description", "qa"),
    Stage.JOINT_OCC_LANGUAGE: ("cot", "description", "qa"),
    Stage.PLANNING_HEAD: ("cot",),
}
_RANDOM_INIT = "random-init"


def _weights_fingerprint(path: Path | None) -> str:
    if path is None:
        return _RANDOM_INIT
    resolved = resolve_checkpoint(path)
    digest = hashlib.sha256((resolved / MODEL_FILE).read_bytes()).hexdigest()
    return f"{resolved.name}:{digest}"


def build_model(config: TrainConfig, tokenizer) -> tuple[OccVLA, OccVLAConfig]:
    """The model a run trains and the config its checkpoints record (see occvla.train.architecture)."""
    saved_config = resolve_model_config(config, tokenizer)
    model_config = saved_config
    if config.stage is Stage.PLANNING_HEAD:
        # Stage 3 always plans from the batch's meta-action fields (the model's "ground truth" path):
        # they hold the labels, or with meta_action_source=predicted the cached predictions swapped
        # in by the task, so no step generates text. A training-time wiring only: the checkpoint records
        # the resolved config, with which inference plans from the meta action the model generates.
        model_config = replace(model_config, planning_meta_source=PlanningMetaSource.GROUND_TRUTH)
    if config.backbone_dir is not None:
        model = OccVLA.from_backbone_dir(model_config, config.backbone_dir)
    else:
        model = OccVLA(model_config)
    model.attach_tokenizer(tokenizer)
    if config.init_from is not None:
        source = resolve_checkpoint(Path(config.init_from))
        weights = _with_fresh_planning_head(config, model, load_model_weights(source), source)
        load_state_strict(model, weights, source=str(source))
    if config.vqvae_from is not None:
        source = resolve_checkpoint(Path(config.vqvae_from))
        _check_vqvae_matches(source, model_config.vqvae)
        load_vqvae_decoder(model.occ_head.decoder, load_model_weights(source), source=str(source))
    if config.occ_stream_from is not None:
        load_occupancy_stream(model, Path(config.occ_stream_from))
    return model, saved_config



# The VQ-VAE fields that shape its decoder (loss weights and the codebook do not).
_DECODER_FIELDS = ("grid_xyz", "num_classes", "class_embed_dim", "base_channels", "channel_mults",
                   "num_res_blocks", "norm_groups", "latent_dim")


def _check_vqvae_matches(source: Path, expected: VQVAEConfig) -> None:
    path = source / MODEL_CONFIG_FILE
    if not path.is_file():
        return  # a VQ-VAE run from before checkpoints held their config: the decoder keys load strictly
    found = read_model_config(path)
    if not isinstance(found, VQVAEConfig):
        raise ModelConfigError(f"{path}: vqvae_from must be a scene VQ-VAE run, this holds a {type(found).__name__}")
    differing = [f"{name}: {getattr(found, name)!r} != model's {getattr(expected, name)!r}"
                 for name in _DECODER_FIELDS if getattr(found, name) != getattr(expected, name)]
    if differing:
        raise ModelConfigError(f"{path}: the VQ-VAE's decoder does not fit this model's occupancy head: "
                               + "; ".join(differing))


def _with_fresh_planning_head(config: TrainConfig, model: OccVLA, weights: dict, source: Path) -> dict:
    """Stage 3 from a run whose planning head never trained (stages 1 and 2 freeze it) and does not fit
    this model's (the ego-history switch flipped against the source: the Table 5 ablation; the visual
    switch off: the head without the pooled visual vector; or a head of
    another input layout, from before a change to its inputs): this run's freshly initialised head
    replaces it; every other key loads strictly. A trained head (a stage-3 source) that does not fit
    is an error."""
    if config.stage is not Stage.PLANNING_HEAD:
        return weights
    prefix = "planning_head."
    fresh = {k: v for k, v in model.state_dict().items() if k.startswith(prefix)}
    found = {k: v for k, v in weights.items() if k.startswith(prefix)}
    if found.keys() == fresh.keys() and all(found[k].shape == fresh[k].shape for k in fresh):
        return weights
    where = str(source / TRAINER_FILE)
    if str(load_trainer_state(source).config.get("stage")) == Stage.PLANNING_HEAD.value:
        planning = model.config.planning
        raise ValueError(f"{where}: a trained planning head cannot initialise this one (use_ego_history="
                         f"{planning.use_ego_history}, use_visual={planning.use_visual}): its parameters have other "
                         "names or shapes (the ego-history or visual switch, or the head's inputs, differ)")
    kept = {k: v for k, v in weights.items() if not k.startswith(prefix)}
    kept.update(fresh)
    return kept


class PredictionMetrics:
    """One `predict` per validation batch: meta-action accuracy on CoT rows, plus occupancy mIoU
    (stage 2) or planning L2 (stage 3)."""

    def __init__(self, stage: Stage):
        self.stage = stage
        self.meta = MetaActionAccuracyMetric()
        self.occupancy = OccupancyMetric() if stage is Stage.JOINT_OCC_LANGUAGE else None
        self.planning = PlanningL2Metric() if stage is Stage.PLANNING_HEAD else None

    def update(self, batch: DrivingBatch, model: nn.Module) -> None:
        prediction = model.predict(batch.observation, with_occupancy=self.occupancy is not None)
        targets = batch.targets
        cot = torch.tensor([t == TextTask.COT.value for t in batch.tasks], device=targets.meta_velocity_B.device)
        if bool(cot.any()):
            rows = cot.nonzero()[:, 0].tolist()
            self.meta.update_from_actions(
                [prediction.meta_actions[r] for r in rows],
                targets.meta_velocity_B[cot],
                targets.meta_direction_B[cot],
                [prediction.meta_action_parsed[r] for r in rows],
            )
        if self.occupancy is not None:
            self.occupancy.update(prediction.occupancy_BXYZ, targets.occ_labels_BXYZ, targets.occ_mask_BXYZ)
        if self.planning is not None:
            self.planning.update(prediction.waypoints_BT2, targets.ego_future_BT2, targets.future_valid_BT)

    def compute(self) -> dict[str, float]:
        out = dict(to_scalars(self.meta.compute()))
        if self.occupancy is not None:
            out.update(to_scalars(self.occupancy.compute()))
        if self.planning is not None:
            out.update(to_scalars(self.planning.compute()))
        return out


def build_occvla_task(config: TrainConfig, info: DistInfo, data: Path) -> StageTask:
    stage = config.stage
    train_dir, val_dir = locate_splits(data)
    tokenizer = load_tokenizer(train_dir / TOKENIZER_DIRNAME)
    model, saved_config = build_model(config, tokenizer)
    configure_stage(model, stage)  # requires_grad before DDP registers its hooks
    backbone = model.config.backbone
    dataset_config = DatasetConfig(
        image_size=backbone.image_size,
        image_tokens_per_view=backbone.tokens_per_view,
        occ_grid_xyz=model.config.grid_xyz,
        occ_mask=OccMaskMode(config.occ_mask),
        tasks=tuple(TextTask(t) for t in (config.text_tasks or _DEFAULT_TASKS[stage])),
        max_text_length=config.max_text_length or backbone.max_sequence_length,
        seed=config.seed,
    )
    try:
        train_config = replace(dataset_config,
                               task_repeats=tuple((TextTask(t), n) for t, n in config.text_task_repeats),
                               cot_action_loss_weight=float(config.cot_action_loss_weight))
    except ValueError as exc:
        raise ValueError(f"TrainConfig.text_task_repeats: {exc} (the run's tasks are "
                         f"{[t.value for t in dataset_config.tasks]})") from None
    train_set = DrivingDataset(train_dir, train_config, tokenizer)
    if len(train_set) == 0:
        omni = [t.value for t in dataset_config.tasks if t.value.startswith("omni_")]
        hint = (f"; {omni} come from OmniDrive-nuScenes: prepare the split with --omnidrive DIR, or "
                "--set 'text_tasks=[cot,qa,description]'" if omni else "")
        raise ValueError(f"{train_dir}: no training items for text_tasks "
                         f"{[t.value for t in dataset_config.tasks]}{hint}")
    val_set = DrivingDataset(val_dir, dataset_config, tokenizer) if val_dir is not None else None

    def token_of(index: int) -> str:
        return train_set.index.entries[train_set.items[index].frame].sample_token

    def describe(index: int) -> str:
        return f"{token_of(index)} (item {index}, task {train_set.items[index].task.value}, split {train_dir})"

    def param_groups(m: nn.Module) -> list[ParamGroup]:
        # Called after wrapping: under FSDP2 the parameters are the sharded ones.
        plan = configure_stage(m, stage)
        return [ParamGroup(g.name, g.params, g.lr_scale) for g in plan.groups]

    def save_tokenizer(run_dir: Path) -> None:
        # Beside the checkpoints, so `occvla eval` / `predict` find it from the run alone.
        final = run_dir / TOKENIZER_DIRNAME
        if final.is_dir():
            return
        with dir_swapped_in(final, tmp=hidden_temp(final, "tmp"), create=False) as tmp:  # .tokenizer.tmp-PID
            tokenizer.save_pretrained(str(tmp))

    task = StageTask(
        name=stage.value,
        model=model,
        model_config=saved_config,
        loss_fn=lambda m, batch: m.compute_loss(batch.observation, batch.targets, stage),
        train_dataset=train_set,
        val_dataset=val_set,
        collate=train_set.collate_fn,
        param_groups=param_groups,
        shard_units=shard_units,
        checkpoint_unit_types=checkpoint_unit_types(),
        make_val_metrics=lambda: [PredictionMetrics(stage)],
        describe_item=describe,
        save_run_files=save_tokenizer,
    )
    if stage is Stage.PLANNING_HEAD:
        _cache_stage3_inputs(task, config, train_set, token_of)
    return task


def _cache_stage3_inputs(task: StageTask, config: TrainConfig, train_set: DrivingDataset,
                         token_of: Callable[[int], str]) -> None:
    """Stage 3 reads two things from the frozen VLM, both computed once before the first step
    (`task.prepare`): the pooled visual vector of every training frame (`plan_cache.FeatureCache`;
    zeros without a prefill when the head does not read it), which the loss then reads instead of
    running the VLM, and, with meta_action_source=predicted,
    the meta action the VLM predicts for it (`plan_cache.PlanCache`), swapped into every training
    batch in place of the label."""
    predicted = config.meta_action_source is MetaActionSource.PREDICTED
    source = _weights_fingerprint(Path(config.init_from) if config.init_from else None)
    holder: dict[str, plan_cache.PlanCache | plan_cache.FeatureCache] = {}

    def prepare(m: nn.Module, device: torch.device, run_dir: Path) -> None:
        if predicted:
            holder["actions"] = plan_cache.load_or_build(
                run_dir, m, train_set, train_set.collate_fn, token_of, device, config.plan_cache_batch_size, source
            )
        planning = m.config.planning
        if planning.use_visual:
            holder["features"] = plan_cache.FeatureCache.build(
                m, train_set, train_set.collate_fn, token_of, device, config.plan_cache_batch_size
            )
        else:  # the head reads no visual vector: none is computed
            holder["features"] = plan_cache.FeatureCache.unread(len(train_set), token_of, planning.visual_dim, device)

    def loss_fn(m: nn.Module, batch: DrivingBatch) -> LossOutput:
        features = holder.get("features")
        pooled_BD = None if features is None else features.lookup(batch.sample_tokens)
        if pooled_BD is None:  # a validation batch, or a task used without prepare(): the VLM runs
            return m.compute_loss(batch.observation, batch.targets, Stage.PLANNING_HEAD)
        return cached_planning_loss(m, batch, pooled_BD)

    task.prepare = prepare
    task.loss_fn = loss_fn
    if predicted:
        # Training batches only: validation keeps the labelled meta actions (its loss is the head's
        # error given the right action; its metrics score what predict() produces).
        task.transform_batch = lambda batch: holder["actions"].apply(batch)


def cached_planning_loss(model: OccVLA, batch: DrivingBatch, pooled_BD: torch.Tensor) -> LossOutput:
    """`OccVLA.compute_loss(..., Stage.PLANNING_HEAD)` with the pooled visual vectors given instead of
    computed: stage 3's model plans from the batch's meta-action fields (`build_model`), so the two
    differ only in where `pooled_BD` comes from."""
    targets = batch.targets
    return model.planning_loss_from(batch.observation, targets, pooled_BD, targets.meta_velocity_B,
                                    targets.meta_direction_B)


def shard_units(model: nn.Module) -> list[nn.Module]:
    """FSDP2 units: each parameter-holding part of every Gemma2 decoder layer (norms, the four
    attention projections, the MLP) and every SigLIP encoder layer.

    Not whole decoder layers: the occupancy stream runs the layers' norms, projections and MLP
    *outside* the layer's own forward (after the text forward, on its cached K/V), so each part must
    gather its parameters in its own forward for both streams.
    """
    units: list[nn.Module] = []
    for layer in model.language_model.layers:
        for name, child in layer.named_children():
            if name == "self_attn":
                units += [m for m in child.children() if any(True for _ in m.parameters())]
            elif any(True for _ in child.parameters()):
                units.append(child)
    units += [m for m in model.backbone.model.vision_tower.modules() if isinstance(m, SiglipEncoderLayer)]
    return units


def checkpoint_unit_types() -> tuple[type[nn.Module], ...]:
    """Recompute the Gemma2 MLPs (the widest activations) and whole SigLIP layers in backward.

    Whole Gemma2 decoder layers are not checkpointed: their forward writes K/V into the cache that
    the occupancy stream reads, and a recomputation would write them again.
    """
    return (Gemma2MLP, SiglipEncoderLayer)
