"""The dataset's choices as enums: which text items a frame yields (`TextTask`) and which Occ3D mask
the occupancy loss sees (`OccMaskMode`). Apart from `dataset.py` (torch) so that a training config
(`occvla.train.config`) is parsed without importing torch. A leaf module: no occvla imports."""

from __future__ import annotations

import enum


class OccMaskMode(enum.Enum):
    CAMERA = "camera"  # the Occ3D camera-visibility mask (default: unobserved != free)
    LIDAR = "lidar"
    NONE = "none"  # every voxel counts: teaches "unobserved = free"


class TextTask(enum.Enum):
    COT = "cot"
    QA = "qa"
    DESCRIPTION = "description"
    # OmniDrive-nuScenes (prepare --omnidrive; occvla/data/omnidrive.py): the paper's stage-1 data.
    OMNI_DESC = "omni_desc"  # the scene description: one item per frame that has one
    OMNI_VQA = "omni_vqa"  # one item per VQA pair
    OMNI_CONV = "omni_conv"  # one item per conversation turn
