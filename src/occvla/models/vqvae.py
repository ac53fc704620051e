"""Scene VQ-VAE (OccWorld-style): a 3D semantic occupancy grid <-> a 2D BEV latent grid.

Shape legend: B batch; X/Y/Z the occupancy grid; C occupancy classes (18); E class embedding (8);
x/y the latent grid (X/4, Y/4); F latent channels (= codebook vector size); K codebook size.

Labels (B, X, Y, Z) -> class embedding (B, X, Y, Z, E) -> height folded into channels
(B, Z*E, X, Y), channel index z*E + e -> 2D encoder -> z (B, F, x, y) -> vector quantiser ->
decoder -> (B, Z*E, X, Y) -> unfolded to (B, E, X, Y, Z) -> logits by a dot product with the same
class embedding (B, C, X, Y, Z). Losses: CE x 10 + Lovasz-softmax x 1 + VQ x 1 (OccWorld).

The quantiser is the plain VQ-VAE one (van den Oord et al. 2017): codebook loss
||sg[z] - e||^2 + beta * commitment ||z - sg[e]||^2 with a straight-through estimator; no EMA
codebook updates and no dead-code restarts.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from occvla.models.lovasz import lovasz_softmax
from occvla.models.occupancy_losses import masked_cross_entropy
from occvla.models.outputs import LossOutput
from occvla.models.vqvae_blocks import Downsample, Level, MidBlock, Upsample, group_norm
from occvla.models.vqvae_config import TINY_GRID_XYZ, VQVAEConfig

__all__ = [
    "TINY_GRID_XYZ",
    "SceneDecoder",
    "SceneEncoder",
    "SceneVQVAE",
    "VQVAEConfig",
    "VectorQuantizer",
    "codebook_perplexity",
]


def fold_height(emb_BXYZE: torch.Tensor) -> torch.Tensor:
    """(B, X, Y, Z, E) -> (B, Z*E, X, Y) with channel index z*E + e."""
    b, x, y, z, e = emb_BXYZE.shape
    return emb_BXYZE.permute(0, 3, 4, 1, 2).reshape(b, z * e, x, y)


def unfold_height(feat_BCXY: torch.Tensor, grid_z: int) -> torch.Tensor:
    """(B, Z*E, X, Y) -> (B, E, X, Y, Z); the inverse of `fold_height`'s channel layout."""
    b, ze, x, y = feat_BCXY.shape
    return feat_BCXY.reshape(b, grid_z, ze // grid_z, x, y).permute(0, 2, 3, 4, 1)


class SceneEncoder(nn.Module):
    """(B, Z*E, X, Y) folded embeddings -> pre-quantisation latent (B, F, x, y)."""

    def __init__(self, config: VQVAEConfig):
        super().__init__()
        chans = config.level_channels
        last = len(chans) - 1
        self.conv_in = nn.Conv2d(config.in_channels, chans[0], kernel_size=3, padding=1)
        self.levels = nn.ModuleList()
        self.downsamples = nn.ModuleList()
        prev = chans[0]
        for i, ch in enumerate(chans):
            self.levels.append(
                Level(prev, ch, config.num_res_blocks, config.norm_groups, attention=i == last)
            )
            self.downsamples.append(Downsample(ch) if i != last else nn.Identity())
            prev = ch
        self.mid = MidBlock(prev, config.norm_groups)
        self.norm_out = group_norm(prev, config.norm_groups)
        self.conv_out = nn.Conv2d(prev, config.latent_dim, kernel_size=3, padding=1)
        # 1x1 into codebook space, as in taming/OccWorld's quant_conv.
        self.quant_conv = nn.Conv2d(config.latent_dim, config.latent_dim, kernel_size=1)

    def forward(self, x_BCXY: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(x_BCXY)
        for level, down in zip(self.levels, self.downsamples, strict=True):
            h = down(level(h))
        h = self.conv_out(F.silu(self.norm_out(self.mid(h))))
        return self.quant_conv(h)


class SceneDecoder(nn.Module):
    """Latent (B, F, x, y) -> class logits (B, C, X, Y, Z).

    It owns the class embedding because the logits are a dot product with it; the encoder side of
    `SceneVQVAE` reads the same table. Being one self-contained module is what lets the occupancy
    head reuse it (with pretrained weights, learning rate 0 in stage 2).
    """

    def __init__(self, config: VQVAEConfig):
        super().__init__()
        self.config = config
        chans = config.level_channels
        top = len(chans) - 1
        self.class_embed = nn.Embedding(config.num_classes, config.class_embed_dim)
        self.post_quant_conv = nn.Conv2d(config.latent_dim, config.latent_dim, kernel_size=1)
        self.conv_in = nn.Conv2d(config.latent_dim, chans[top], kernel_size=3, padding=1)
        self.mid = MidBlock(chans[top], config.norm_groups)
        self.levels = nn.ModuleList()
        self.upsamples = nn.ModuleList()
        prev = chans[top]
        for i in reversed(range(len(chans))):
            self.levels.append(
                Level(prev, chans[i], config.num_res_blocks, config.norm_groups, attention=i == top)
            )
            self.upsamples.append(Upsample(chans[i]) if i != 0 else nn.Identity())
            prev = chans[i]
        self.norm_out = group_norm(prev, config.norm_groups)
        self.conv_out = nn.Conv2d(prev, config.in_channels, kernel_size=3, padding=1)

    def forward(self, z_BFxy: torch.Tensor) -> torch.Tensor:
        expected = (self.config.latent_dim, *self.config.latent_xy)
        if tuple(z_BFxy.shape[1:]) != expected:
            raise ValueError(
                f"SceneDecoder expects a latent of shape (B, {expected}), got {tuple(z_BFxy.shape)}"
            )
        h = self.mid(self.conv_in(self.post_quant_conv(z_BFxy)))
        for level, up in zip(self.levels, self.upsamples, strict=True):
            h = up(level(h))
        feat_BCXY = self.conv_out(F.silu(self.norm_out(h)))
        feat_BEXYZ = unfold_height(feat_BCXY, self.config.grid_xyz[2])
        return torch.einsum("bexyz,ce->bcxyz", feat_BEXYZ, self.class_embed.weight.to(feat_BEXYZ.dtype))


class VectorQuantizer(nn.Module):
    """Nearest-codebook quantiser with codebook + commitment losses and straight-through gradients."""

    def __init__(self, codebook_size: int, dim: int, beta: float):
        super().__init__()
        self.beta = beta
        self.codebook = nn.Embedding(codebook_size, dim)
        # taming/OccWorld init: small uniform, so early codes sit near the origin with the latents.
        nn.init.uniform_(self.codebook.weight, -1.0 / codebook_size, 1.0 / codebook_size)

    def forward(self, z_BFxy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, f, x, y = z_BFxy.shape
        # fp32 with autocast off: autocast would run the distance matmul in bf16, whose 8-bit
        # mantissa cannot separate nearby codes (|z|^2 - 2 z.e + |e|^2 cancels catastrophically).
        with torch.autocast(device_type=z_BFxy.device.type, enabled=False):
            z_NF = z_BFxy.permute(0, 2, 3, 1).reshape(-1, f).float()
            codes_KF = self.codebook.weight.float()
            dist_NK = z_NF.pow(2).sum(1, keepdim=True) - 2.0 * z_NF @ codes_KF.T + codes_KF.pow(2).sum(1)
            idx_N = dist_NK.argmin(dim=1)
            zq_NF = codes_KF[idx_N]
            vq_loss = F.mse_loss(zq_NF, z_NF.detach()) + self.beta * F.mse_loss(z_NF, zq_NF.detach())
            zq_NF = z_NF + (zq_NF - z_NF).detach()  # straight-through: decoder grads reach the encoder
        zq_BFxy = zq_NF.reshape(b, x, y, f).permute(0, 3, 1, 2).to(z_BFxy.dtype)
        return zq_BFxy, vq_loss, idx_N.reshape(b, x, y)

    def lookup(self, idx_Bxy: torch.Tensor) -> torch.Tensor:
        """Codebook indices (B, x, y) -> quantised latent (B, F, x, y)."""
        return self.codebook(idx_Bxy).permute(0, 3, 1, 2)


def codebook_perplexity(idx_Bxy: torch.Tensor, codebook_size: int) -> torch.Tensor:
    """exp(entropy) of the code histogram: the effective number of codes in use (1 = collapsed,
    codebook_size = uniform). A training diagnostic; float32 scalar, no host sync."""
    counts_K = torch.bincount(idx_Bxy.reshape(-1), minlength=codebook_size).float()
    probs_K = counts_K / counts_K.sum().clamp_min(1.0)
    return torch.exp(-(probs_K * torch.log(probs_K.clamp_min(1e-12))).sum())


class SceneVQVAE(nn.Module):
    def __init__(self, config: VQVAEConfig):
        super().__init__()
        self.config = config
        self.encoder = SceneEncoder(config)
        self.quantizer = VectorQuantizer(config.codebook_size, config.latent_dim, config.beta)
        self.decoder = SceneDecoder(config)

    def _check_labels(self, labels_BXYZ: torch.Tensor) -> None:
        if labels_BXYZ.dim() != 4 or tuple(labels_BXYZ.shape[1:]) != self.config.grid_xyz:
            raise ValueError(
                f"SceneVQVAE expects labels of shape (B, {self.config.grid_xyz}), got {tuple(labels_BXYZ.shape)}"
            )
        if labels_BXYZ.dtype not in (torch.int64, torch.int32, torch.uint8):
            raise ValueError(f"SceneVQVAE expects integer class-id labels, got dtype {labels_BXYZ.dtype}")

    def encode(self, labels_BXYZ: torch.Tensor) -> torch.Tensor:
        """Class ids (B, X, Y, Z) -> pre-quantisation latent z (B, F, x, y)."""
        self._check_labels(labels_BXYZ)
        emb_BXYZE = self.decoder.class_embed(labels_BXYZ.long())
        return self.encoder(fold_height(emb_BXYZE))

    def quantize(self, z_BFxy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (zq (B, F, x, y) with straight-through gradients, vq loss (scalar), indices (B, x, y))."""
        return self.quantizer(z_BFxy)

    def decode(self, z_BFxy: torch.Tensor) -> torch.Tensor:
        """Latent (B, F, x, y) -> logits (B, C, X, Y, Z)."""
        return self.decoder(z_BFxy)

    def forward(self, labels_BXYZ: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (logits (B, C, X, Y, Z), vq loss, codebook indices (B, x, y))."""
        zq_BFxy, vq_loss, idx_Bxy = self.quantize(self.encode(labels_BXYZ))
        return self.decode(zq_BFxy), vq_loss, idx_Bxy

    def compute_loss(self, labels_BXYZ: torch.Tensor, mask_BXYZ: torch.Tensor | None = None) -> LossOutput:
        """CE x ce_weight + Lovasz-softmax x lovasz_weight + VQ x vq_weight.

        `mask_BXYZ` (bool) restricts CE and Lovasz to True voxels; None uses every voxel (OccWorld
        trains its VAE on the full grid). `terms` holds the unweighted, detached components.
        """
        if mask_BXYZ is not None and mask_BXYZ.shape != labels_BXYZ.shape:
            raise ValueError(
                f"SceneVQVAE.compute_loss: mask shape {tuple(mask_BXYZ.shape)} != labels shape "
                f"{tuple(labels_BXYZ.shape)}"
            )
        logits_BCXYZ, vq_loss, _ = self(labels_BXYZ)
        labels_BXYZ = labels_BXYZ.long()
        ce = masked_cross_entropy(logits_BCXYZ, labels_BXYZ, mask_BXYZ)
        lovasz = lovasz_softmax(logits_BCXYZ.float().softmax(dim=1), labels_BXYZ, mask_BXYZ)
        cfg = self.config
        total = cfg.ce_weight * ce + cfg.lovasz_weight * lovasz + cfg.vq_weight * vq_loss
        return LossOutput(
            total=total,
            terms={"ce": ce.detach(), "lovasz": lovasz.detach(), "vq": vq_loss.detach()},
        )

    @torch.no_grad()
    def reconstruct(self, labels_BXYZ: torch.Tensor) -> torch.Tensor:
        """Class ids (B, X, Y, Z) -> reconstructed class ids (B, X, Y, Z), int64."""
        logits_BCXYZ, _, _ = self(labels_BXYZ)
        return logits_BCXYZ.argmax(dim=1)
