"""Masked voxel cross-entropy shared by the VQ-VAE and the occupancy head.

Shape legend: B batch, C classes, X/Y/Z the occupancy grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def masked_cross_entropy(
    logits_BCXYZ: torch.Tensor,
    labels_BXYZ: torch.Tensor,
    mask_BXYZ: torch.Tensor | None,
    class_weights_C: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-entropy averaged over the voxels where `mask_BXYZ` is True (all voxels when None).

    With class weights the average is weighted (sum w_y * ce / sum w_y, torch's convention). An
    empty mask gives 0 (with zero gradient) and no host sync: the denominator is swapped for 1
    where it is 0 rather than branched on in Python.
    """
    ce_BXYZ = F.cross_entropy(logits_BCXYZ.float(), labels_BXYZ, reduction="none")
    weight_BXYZ = (
        torch.ones_like(ce_BXYZ) if class_weights_C is None else class_weights_C.float()[labels_BXYZ]
    )
    if mask_BXYZ is not None:
        weight_BXYZ = weight_BXYZ * mask_BXYZ.to(weight_BXYZ.dtype)
    denom = weight_BXYZ.sum()
    return (ce_BXYZ * weight_BXYZ).sum() / torch.where(denom > 0, denom, torch.ones_like(denom))
