"""Occupancy-only data for the VQ-VAE stage: Occ3D labels, pooled to the model grid.

Shape legend: B batch, X/Y/Z the model's occupancy grid (pooled from Occ3D's 200 x 200 x 16).

The source is an Occ3D-nuScenes root (`gts/<scene>/<token>/labels.npz` + `annotations.json` with
the train/val scene lists) — exactly what stage 0 needs — or the frames of a prepared split. Loading
is deterministic: no augmentation, so an index always gives the same tensors.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import torch
from torch.utils.data import Dataset

from occvla.config_validation import require_enum
from occvla.data.dataset_options import OccMaskMode
from occvla.data.errors import DataFormatError
from occvla.data.occ3d import LABEL_FILENAME, load_occ3d_label, load_scene_split
from occvla.data.occ_pool import pool_mask, pool_semantics
from occvla.data.records import read_index, read_record


@dataclass(frozen=True)
class OccupancyFrame:
    scene_name: str
    sample_token: str
    label_path: Path

    @property
    def name(self) -> str:
        return f"{self.scene_name}/{self.sample_token} ({self.label_path})"


@dataclass
class OccupancyBatch:
    labels_BXYZ: torch.Tensor  # int64 class ids in [0, 18)
    mask_BXYZ: torch.Tensor  # bool: where the loss and the metrics look
    sample_tokens: list[str]

    @property
    def batch_size(self) -> int:
        return self.labels_BXYZ.shape[0]

    def _map(self, fn) -> OccupancyBatch:
        return replace(self, **{f.name: fn(getattr(self, f.name)) for f in fields(self)
                                if isinstance(getattr(self, f.name), torch.Tensor)})

    def to(self, device: torch.device | str, non_blocking: bool = False) -> OccupancyBatch:
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> OccupancyBatch:
        return self._map(lambda t: t.pin_memory())


def frames_in_occ3d(occ3d_root: Path, split: str) -> list[OccupancyFrame]:
    """Every label of the scenes `annotations.json` lists for `split`, in (scene, token) order."""
    gts = Path(occ3d_root) / "gts"
    frames = []
    for scene in load_scene_split(Path(occ3d_root), split):
        scene_dir = gts / scene
        if not scene_dir.is_dir():
            raise DataFormatError(f"{scene_dir}: scene {scene!r} of split {split!r} has no label directory")
        for sample_dir in sorted(p for p in scene_dir.iterdir() if p.is_dir()):
            frames.append(OccupancyFrame(scene, sample_dir.name, sample_dir / LABEL_FILENAME))
    if not frames:
        raise DataFormatError(f"{occ3d_root}: split {split!r} holds no labels under {gts}")
    return frames


def frames_in_prepared_split(split_dir: Path) -> list[OccupancyFrame]:
    """The occupancy label of every frame of a prepared split (its index names the Occ3D root)."""
    index = read_index(Path(split_dir))
    frames = []
    for entry in index.entries:
        record = read_record(Path(split_dir), entry.sample_token)
        frames.append(OccupancyFrame(entry.scene_name, entry.sample_token, Path(index.occ3d_root) / record.occ_path))
    return frames


class OccupancyDataset(Dataset):
    def __init__(self, frames: list[OccupancyFrame], grid_xyz: tuple[int, int, int],
                 mask_mode: OccMaskMode = OccMaskMode.CAMERA):
        require_enum("OccupancyDataset", "mask_mode", mask_mode, OccMaskMode)
        self.frames = list(frames)
        self.grid_xyz = tuple(grid_xyz)
        self.mask_mode = mask_mode

    def __len__(self) -> int:
        return len(self.frames)

    def describe(self, index: int) -> str:
        return self.frames[index].name

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, str]:
        frame = self.frames[index]
        label = load_occ3d_label(frame.label_path)
        labels_XYZ = torch.from_numpy(pool_semantics(label.semantics_XYZ, self.grid_xyz).astype("int64"))
        if self.mask_mode is OccMaskMode.NONE:
            mask_XYZ = torch.ones(self.grid_xyz, dtype=torch.bool)
        else:
            full = label.mask_camera_XYZ if self.mask_mode is OccMaskMode.CAMERA else label.mask_lidar_XYZ
            mask_XYZ = torch.from_numpy(pool_mask(full, self.grid_xyz).copy())
        return labels_XYZ, mask_XYZ, frame.sample_token


def collate_occupancy(items: list[tuple[torch.Tensor, torch.Tensor, str]]) -> OccupancyBatch:
    return OccupancyBatch(
        labels_BXYZ=torch.stack([i[0] for i in items]),
        mask_BXYZ=torch.stack([i[1] for i in items]),
        sample_tokens=[i[2] for i in items],
    )
