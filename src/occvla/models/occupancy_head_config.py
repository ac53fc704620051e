"""Configuration of the occupancy head: occupancy-query hidden states -> VQ-VAE latent -> logits.

Each of the Q = qx * qy occupancy queries projects to a p x p patch of latent cells, so the query
grid times the patch size must equal the VQ-VAE latent grid (e.g. 25 x 25 queries, p = 2 -> 50 x 50,
the paper's ~600 queries over the Occ3D latent).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from occvla.config_validation import non_negative_number, positive_int, require_enum
from occvla.constants import NUM_OCC_CLASSES
from occvla.models.vqvae_config import VQVAEConfig


class OccLossMask(enum.Enum):
    """Which voxels the occupancy cross-entropy looks at.

    CAMERA: only where the batch's `occ_mask_BXYZ` is True (the camera-visibility mask; default,
    because Occ3D stores unobserved voxels as "free" and an unmasked loss teaches "unobserved = free").
    NONE: every voxel.
    """

    CAMERA = "camera"
    NONE = "none"


@dataclass(frozen=True)
class OccupancyHeadConfig:
    hidden_size: int  # D: the VLM text hidden size the occupancy queries carry
    query_grid: tuple[int, int]  # (qx, qy); queries are row-major: q = ix * qy + iy
    patch_size: int  # p: each query projects to a p x p patch of latent cells
    latent_dim: int  # F: the VQ-VAE latent channels
    num_classes: int = NUM_OCC_CLASSES
    loss_mask: OccLossMask = OccLossMask.CAMERA
    class_weights: tuple[float, ...] | None = None  # per-class CE weights, None = uniform

    def __post_init__(self) -> None:
        owner = "OccupancyHeadConfig"
        for name in ("hidden_size", "patch_size", "latent_dim", "num_classes"):
            positive_int(owner, name, getattr(self, name))
        if len(self.query_grid) != 2:
            raise ValueError(
                f"OccupancyHeadConfig.query_grid must be two positive ints (qx, qy), got {self.query_grid!r}"
            )
        for i, n in enumerate(self.query_grid):
            positive_int(owner, f"query_grid[{i}]", n)
        require_enum(owner, "loss_mask", self.loss_mask, OccLossMask)
        if self.class_weights is not None:
            if len(self.class_weights) != self.num_classes:
                raise ValueError(
                    f"OccupancyHeadConfig.class_weights must be None or {self.num_classes} non-negative "
                    f"numbers, got {self.class_weights!r}"
                )
            for i, w in enumerate(self.class_weights):
                non_negative_number(owner, f"class_weights[{i}]", w)

    @property
    def num_queries(self) -> int:
        return self.query_grid[0] * self.query_grid[1]

    @property
    def latent_xy(self) -> tuple[int, int]:
        return (self.query_grid[0] * self.patch_size, self.query_grid[1] * self.patch_size)

    @classmethod
    def for_vqvae(
        cls,
        vqvae: VQVAEConfig,
        hidden_size: int,
        patch_size: int,
        loss_mask: OccLossMask = OccLossMask.CAMERA,
        class_weights: tuple[float, ...] | None = None,
    ) -> OccupancyHeadConfig:
        """The head that fills `vqvae`'s latent grid with p x p patches per query."""
        lx, ly = vqvae.latent_xy
        if lx % patch_size or ly % patch_size:
            raise ValueError(f"patch_size={patch_size} must divide the VQ-VAE latent grid {vqvae.latent_xy}")
        return cls(
            hidden_size=hidden_size,
            query_grid=(lx // patch_size, ly // patch_size),
            patch_size=patch_size,
            latent_dim=vqvae.latent_dim,
            num_classes=vqvae.num_classes,
            loss_mask=loss_mask,
            class_weights=class_weights,
        )
