"""Scene VQ-VAE (OccWorld-style). The model lands next; the config is importable from here."""

from occvla.models.vqvae_config import TINY_GRID_XYZ, VQVAEConfig

__all__ = ["TINY_GRID_XYZ", "VQVAEConfig"]
