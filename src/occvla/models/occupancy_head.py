"""Occupancy head (paper §3.2): occupancy-query hidden states -> latent grid -> VQ-VAE decoder -> logits.

Shape legend: B batch; Q occupancy queries (qx * qy, row-major: q = ix * qy + iy); D VLM hidden
size; p patch size; F latent channels; x/y the latent grid (qx * p, qy * p); C classes (18);
X/Y/Z the occupancy grid.

Each query's last hidden state is projected to a p x p patch of F-channel latent cells; the patches
tile the latent grid in query order, and the scene VQ-VAE's decoder (pretrained, learning rate 0 in
stage 2, still in the graph so gradients reach the projector and the VLM) turns it into logits.
The latent is continuous: it is not snapped to the codebook.

Memory. The logits hold B * 18 * X * Y * Z values: 11.52 M per sample at the Occ3D grid
(200 x 200 x 16), i.e. 46 MB in fp32 or 23 MB in bf16, and the cross-entropy keeps an fp32
log-softmax of the same size for backward. The decoder's activations dominate, not the logits:
benchmarks/vqvae_heads_memory.py measures what one sample's forward + CE saves for backward at the
Occ3D grid (D = 2304, 625 queries, p = 2; README's "Measured numbers" has the figures). On CPU, SDPA
also keeps the three 2,500 x 2,500 attention maps; fused GPU kernels do not.
"""

from __future__ import annotations

import torch
from torch import nn

from occvla.models.occupancy_head_config import OccLossMask, OccupancyHeadConfig
from occvla.models.occupancy_losses import masked_cross_entropy
from occvla.models.vqvae import SceneDecoder

__all__ = ["OccLossMask", "OccupancyHead", "OccupancyHeadConfig"]


def queries_to_latent(
    patches_BQK: torch.Tensor, query_grid: tuple[int, int], patch_size: int, latent_dim: int
) -> torch.Tensor:
    """(B, Q, p*p*F) per-query patches -> (B, F, qx*p, qy*p) latent grid.

    Query (ix, iy) fills latent cells [ix*p, (ix+1)*p) x [iy*p, (iy+1)*p); within a query's
    vector the layout is (px, py, F), F fastest.
    """
    b = patches_BQK.shape[0]
    qx, qy = query_grid
    p = patch_size
    grid_B_qx_qy_px_py_F = patches_BQK.reshape(b, qx, qy, p, p, latent_dim)
    return grid_B_qx_qy_px_py_F.permute(0, 5, 1, 3, 2, 4).reshape(b, latent_dim, qx * p, qy * p)


class OccupancyHead(nn.Module):
    def __init__(self, config: OccupancyHeadConfig, decoder: SceneDecoder):
        super().__init__()
        dec_cfg = decoder.config
        if (dec_cfg.latent_dim, dec_cfg.latent_xy, dec_cfg.num_classes) != (
            config.latent_dim,
            config.latent_xy,
            config.num_classes,
        ):
            raise ValueError(
                "OccupancyHeadConfig does not match the VQ-VAE decoder: head latent_dim/latent_xy/num_classes "
                f"{config.latent_dim}/{config.latent_xy}/{config.num_classes} vs decoder "
                f"{dec_cfg.latent_dim}/{dec_cfg.latent_xy}/{dec_cfg.num_classes}"
            )
        self.config = config
        self.projector = nn.Linear(config.hidden_size, config.patch_size**2 * config.latent_dim)
        self.decoder = decoder
        weights = None if config.class_weights is None else torch.tensor(config.class_weights)
        # Not persistent: the config is the source of truth, checkpoints stay config-independent.
        self.register_buffer("class_weights_C", weights, persistent=False)

    def latent(self, occ_BQD: torch.Tensor) -> torch.Tensor:
        """Occupancy-query hidden states (B, Q, D) -> latent grid (B, F, x, y)."""
        cfg = self.config
        if occ_BQD.dim() != 3 or occ_BQD.shape[1:] != (cfg.num_queries, cfg.hidden_size):
            raise ValueError(
                f"OccupancyHead expects hidden states (B, {cfg.num_queries}, {cfg.hidden_size}), "
                f"got {tuple(occ_BQD.shape)}"
            )
        return queries_to_latent(self.projector(occ_BQD), cfg.query_grid, cfg.patch_size, cfg.latent_dim)

    def forward(self, occ_BQD: torch.Tensor) -> torch.Tensor:
        """(B, Q, D) -> logits (B, C, X, Y, Z)."""
        latent_BFxy = self.latent(occ_BQD)
        return self.decoder(latent_BFxy.to(self.decoder.post_quant_conv.weight.dtype))

    def loss(
        self, logits_BCXYZ: torch.Tensor, labels_BXYZ: torch.Tensor, mask_BXYZ: torch.Tensor | None
    ) -> torch.Tensor:
        """Cross-entropy, mean over the voxels the config's mask mode selects.

        CAMERA uses `mask_BXYZ` (required); NONE ignores it. An empty mask gives 0, no host sync.
        """
        if logits_BCXYZ.shape[2:] != labels_BXYZ.shape[1:] or logits_BCXYZ.shape[0] != labels_BXYZ.shape[0]:
            raise ValueError(
                f"OccupancyHead.loss: logits {tuple(logits_BCXYZ.shape)} do not match labels "
                f"{tuple(labels_BXYZ.shape)}"
            )
        mask = None
        if self.config.loss_mask is OccLossMask.CAMERA:
            if mask_BXYZ is None:
                raise ValueError("OccupancyHead.loss: loss_mask='camera' needs mask_BXYZ, got None")
            if mask_BXYZ.shape != labels_BXYZ.shape:
                raise ValueError(
                    f"OccupancyHead.loss: mask {tuple(mask_BXYZ.shape)} != labels {tuple(labels_BXYZ.shape)}"
                )
            mask = mask_BXYZ
        return masked_cross_entropy(logits_BCXYZ, labels_BXYZ.long(), mask, self.class_weights_C)
