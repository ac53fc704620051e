"""2D building blocks of the scene VQ-VAE (the LDM / taming-transformers family OccWorld uses).

Shape legend: B batch, C channels, H/W the BEV plane (the occupancy grid's X/Y at some level).
All blocks keep H and W except Downsample (halves them) and Upsample (doubles them).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# GroupNorm epsilon of the LDM/OccWorld blocks (smaller than torch's 1e-5 default).
NORM_EPS = 1e-6


def group_norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(num_groups=groups, num_channels=channels, eps=NORM_EPS, affine=True)


class ResBlock(nn.Module):
    """Pre-activation residual block: (GN, SiLU, conv3x3) x 2 plus a 1x1 shortcut when C changes."""

    def __init__(self, in_channels: int, out_channels: int, norm_groups: int):
        super().__init__()
        self.norm1 = group_norm(in_channels, norm_groups)
        self.conv1 = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1)
        self.norm2 = group_norm(out_channels, norm_groups)
        self.conv2 = nn.Conv2d(out_channels, out_channels, kernel_size=3, padding=1)
        self.shortcut = (
            nn.Conv2d(in_channels, out_channels, kernel_size=1)
            if in_channels != out_channels
            else nn.Identity()
        )

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        h_BCHW = self.conv1(F.silu(self.norm1(x_BCHW)))
        h_BCHW = self.conv2(F.silu(self.norm2(h_BCHW)))
        return self.shortcut(x_BCHW) + h_BCHW


class SelfAttention2D(nn.Module):
    """Single-head self-attention over all H*W positions, residual; used only at the lowest
    resolution (50 x 50 = 2,500 tokens at the Occ3D grid), where it is affordable."""

    def __init__(self, channels: int, norm_groups: int):
        super().__init__()
        self.norm = group_norm(channels, norm_groups)
        self.qkv = nn.Conv2d(channels, 3 * channels, kernel_size=1)
        self.proj_out = nn.Conv2d(channels, channels, kernel_size=1)

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x_BCHW.shape
        qkv_B3CN = self.qkv(self.norm(x_BCHW)).reshape(b, 3, c, h * w)
        q_BNC, k_BNC, v_BNC = (qkv_B3CN[:, i].transpose(1, 2) for i in range(3))
        # SDPA is safe here (no soft-capping in this network) and picks a memory-efficient kernel.
        out_BNC = F.scaled_dot_product_attention(q_BNC.unsqueeze(1), k_BNC.unsqueeze(1), v_BNC.unsqueeze(1))
        out_BCHW = out_BNC.squeeze(1).transpose(1, 2).reshape(b, c, h, w)
        return x_BCHW + self.proj_out(out_BCHW)


class Downsample(nn.Module):
    """Strided 3x3 conv: H, W -> H/2, W/2 (inputs are even by config validation)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, kernel_size=3, stride=2, padding=1)

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        return self.conv(x_BCHW)


class Upsample(nn.Module):
    """Nearest x2 then 3x3 conv (no transposed conv: avoids checkerboard artefacts)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, kernel_size=3, padding=1)

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x_BCHW, scale_factor=2.0, mode="nearest"))


class Level(nn.Module):
    """One resolution level: residual blocks, each followed by attention when `attention` is set."""

    def __init__(
        self, in_channels: int, out_channels: int, num_blocks: int, norm_groups: int, attention: bool
    ):
        super().__init__()
        self.blocks = nn.ModuleList(
            ResBlock(in_channels if i == 0 else out_channels, out_channels, norm_groups)
            for i in range(num_blocks)
        )
        self.attns = nn.ModuleList(
            SelfAttention2D(out_channels, norm_groups) if attention else nn.Identity()
            for _ in range(num_blocks)
        )

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        for block, attn in zip(self.blocks, self.attns, strict=True):
            x_BCHW = attn(block(x_BCHW))
        return x_BCHW


class MidBlock(nn.Module):
    """ResBlock -> attention -> ResBlock at the lowest resolution (LDM's "mid")."""

    def __init__(self, channels: int, norm_groups: int):
        super().__init__()
        self.block1 = ResBlock(channels, channels, norm_groups)
        self.attn = SelfAttention2D(channels, norm_groups)
        self.block2 = ResBlock(channels, channels, norm_groups)

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        return self.block2(self.attn(self.block1(x_BCHW)))
