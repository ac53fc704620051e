"""Stage "vqvae": the scene VQ-VAE learns to reconstruct Occ3D occupancy (OccWorld's recipe).

Data: an Occ3D root or prepared splits (`occ_dataset.py`). Loss: CE x 10 + Lovasz x 1 + VQ x 1 (`SceneVQVAE.compute_loss`), masked per `TrainConfig.occ_mask`.
Validation adds the reconstruction's Occ3D mIoU and geometric IoU on a few batches.
"""

from __future__ import annotations

from pathlib import Path

from torch import nn

from occvla.data.occ3d import load_scene_split
from occvla.metrics.occupancy import OccupancyMetric
from occvla.metrics.scalars import to_scalars
from occvla.models.checkpoint import load_model_weights, load_state_strict, resolve_checkpoint
from occvla.models.outputs import LossOutput
from occvla.models.vqvae import SceneVQVAE
from occvla.models.vqvae_blocks import Level
from occvla.train.architecture import resolve_vqvae_config
from occvla.train.config import TrainConfig
from occvla.train.distributed import DistInfo
from occvla.train.occ_dataset import (
    OccupancyBatch,
    OccupancyDataset,
    collate_occupancy,
    frames_in_occ3d,
    frames_in_prepared_split,
)
from occvla.train.splits import is_prepared, locate_splits
from occvla.train.task import ParamGroup, StageTask


def _vqvae_loss(model: nn.Module, batch: OccupancyBatch) -> LossOutput:
    return model.compute_loss(batch.labels_BXYZ, batch.mask_BXYZ)


class ReconstructionMetric:
    """Occ3D mIoU / geometric IoU of the VQ-VAE's reconstruction inside the batch mask."""

    def __init__(self) -> None:
        self.metric = OccupancyMetric()

    def update(self, batch: OccupancyBatch, model: nn.Module) -> None:
        self.metric.update(model.reconstruct(batch.labels_BXYZ), batch.labels_BXYZ, batch.mask_BXYZ)

    def compute(self) -> dict[str, float]:
        return to_scalars(self.metric.compute())


def _all_parameters(model: nn.Module) -> list[ParamGroup]:
    return [ParamGroup(name="vqvae", params=list(model.parameters()))]


def _start_weights(config: TrainConfig, model: SceneVQVAE) -> None:
    """init_from: a VQ-VAE run this one fine-tunes (e.g. the base's on a new world), loaded strictly."""
    if config.init_from is not None:
        source = resolve_checkpoint(Path(config.init_from))
        load_state_strict(model, load_model_weights(source), source=str(source))


def build_vqvae_task(config: TrainConfig, info: DistInfo, data: Path) -> StageTask:
    """`data`: an Occ3D root (gts/ + annotations.json) or a prepared data directory / split.
    Random-initialised, or `init_from` a VQ-VAE run (its architecture and weights)."""
    vq_config = resolve_vqvae_config(config)
    model = SceneVQVAE(vq_config)
    _start_weights(config, model)
    if is_prepared(data):
        train_dir, val_dir = locate_splits(data)
        train_frames = frames_in_prepared_split(train_dir)
        val_frames = frames_in_prepared_split(val_dir) if val_dir is not None else []
    else:
        train_frames = frames_in_occ3d(data, "train")
        # An Occ3D root may list no validation scenes; validation then reports nothing.
        val_frames = frames_in_occ3d(data, "val") if load_scene_split(data, "val") else []
    train_set = OccupancyDataset(train_frames, vq_config.grid_xyz, config.occ_mask)
    val_set = OccupancyDataset(val_frames, vq_config.grid_xyz, config.occ_mask) if val_frames else None
    return StageTask(
        name="vqvae",
        model=model,
        model_config=vq_config,
        loss_fn=_vqvae_loss,
        train_dataset=train_set,
        val_dataset=val_set,
        collate=collate_occupancy,
        param_groups=_all_parameters,
        shard_units=lambda model: [m for m in model.modules() if isinstance(m, Level)],
        checkpoint_unit_types=(Level,),
        make_val_metrics=lambda: [ReconstructionMetric()],
        describe_item=train_set.describe,
    )
