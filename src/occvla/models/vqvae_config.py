"""Configuration of the scene VQ-VAE (OccWorld-style occupancy autoencoder) and its two presets.

The VQ-VAE is a 2D BEV network: each voxel's class becomes an 8-d embedding and the height axis is
folded into channels (Z * 8), so a 200 x 200 x 16 grid is a 200 x 200 image with 128 channels.
Every level but the last halves X and Y, so the latent grid is X / 2^(levels-1) by Y / 2^(levels-1).
"""

from __future__ import annotations

from dataclasses import dataclass

from occvla.config_validation import non_negative_number, positive_int
from occvla.constants import NUM_OCC_CLASSES, OCC_GRID_SHAPE

# The tiny grid is the Occ3D range at 0.8 m (every axis pooled by 2): 100 x 100 x 8.
TINY_GRID_XYZ: tuple[int, int, int] = tuple(n // 2 for n in OCC_GRID_SHAPE)  # type: ignore[assignment]


@dataclass(frozen=True)
class VQVAEConfig:
    grid_xyz: tuple[int, int, int] = OCC_GRID_SHAPE
    num_classes: int = NUM_OCC_CLASSES
    class_embed_dim: int = 8  # OccWorld's "expansion": 16 heights * 8 = 128 input channels
    base_channels: int = 64  # OccWorld's base_channel
    channel_mults: tuple[int, ...] = (1, 2, 4)  # one level each; all but the last downsample x2
    num_res_blocks: int = 2  # per level, encoder and decoder alike (OccWorld dropped LDM's extra decoder block)
    norm_groups: int = 32  # GroupNorm groups; must divide every level's channel count
    latent_dim: int = 128  # F: channels of the latent grid == codebook vector size
    codebook_size: int = 512
    beta: float = 1.0  # commitment weight in the VQ loss (OccWorld uses 1)
    ce_weight: float = 10.0
    lovasz_weight: float = 1.0
    vq_weight: float = 1.0

    def __post_init__(self) -> None:
        owner = "VQVAEConfig"
        for name in (
            "num_classes",
            "class_embed_dim",
            "base_channels",
            "num_res_blocks",
            "norm_groups",
            "latent_dim",
            "codebook_size",
        ):
            positive_int(owner, name, getattr(self, name))
        if len(self.grid_xyz) != 3:
            raise ValueError(
                f"VQVAEConfig.grid_xyz must be three positive ints (X, Y, Z), got {self.grid_xyz!r}"
            )
        for i, n in enumerate(self.grid_xyz):
            positive_int(owner, f"grid_xyz[{i}]", n)
        if len(self.channel_mults) < 1:
            raise ValueError(
                f"VQVAEConfig.channel_mults must be a non-empty tuple of positive ints, got {self.channel_mults!r}"
            )
        for i, m in enumerate(self.channel_mults):
            positive_int(owner, f"channel_mults[{i}]", m)
        factor = self.downsample_factor
        x, y, _ = self.grid_xyz
        if x % factor or y % factor:
            raise ValueError(
                f"VQVAEConfig.grid_xyz X and Y must be divisible by the downsample factor {factor} "
                f"(2^(len(channel_mults)-1)), got {self.grid_xyz!r}"
            )
        # Only the levels' features are group-normalised (the input and the latent are conv'd).
        if any(ch % self.norm_groups for ch in self.level_channels):
            raise ValueError(
                f"VQVAEConfig.norm_groups={self.norm_groups} must divide every level's channel count "
                f"{self.level_channels}"
            )
        for name in ("beta", "ce_weight", "lovasz_weight", "vq_weight"):
            non_negative_number(owner, name, getattr(self, name))

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.channel_mults) - 1)

    @property
    def in_channels(self) -> int:
        """Channels after folding height into the class embedding: Z * class_embed_dim."""
        return self.grid_xyz[2] * self.class_embed_dim

    @property
    def level_channels(self) -> tuple[int, ...]:
        return tuple(self.base_channels * m for m in self.channel_mults)

    @property
    def latent_xy(self) -> tuple[int, int]:
        return (self.grid_xyz[0] // self.downsample_factor, self.grid_xyz[1] // self.downsample_factor)

    @classmethod
    def full(cls) -> VQVAEConfig:
        """Occ3D-nuScenes grid 200 x 200 x 16 -> 50 x 50 x 128 latent, codebook 512 x 128: OccWorld's
        config/train_vqvae.py exactly, so its checkpoint imports (`occvla import-occworld`)."""
        return cls()

    @classmethod
    def tiny(cls) -> VQVAEConfig:
        """100 x 100 x 8 grid (0.8 m) -> 25 x 25 x 32 latent; small enough for CPU tests and the demo."""
        return cls(
            grid_xyz=TINY_GRID_XYZ,
            base_channels=16,
            norm_groups=8,
            latent_dim=32,
            codebook_size=128,
        )
