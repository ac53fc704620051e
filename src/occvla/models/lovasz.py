"""Lovász-softmax loss (Berman, Rannen Triki, Blaschko, CVPR 2018): a convex surrogate of the
per-class Jaccard loss 1 - IoU, averaged over the classes present in the labels.

Shape legend: B batch, C classes, N flattened positions (any trailing spatial axes, e.g. X, Y, Z).

For class c with foreground indicator fg and errors m = |fg - p_c|, the loss is the Lovász
extension of the Jaccard loss evaluated at m: sort m in decreasing order and take
sum_i m_(i) * (J(i) - J(i-1)), where J(i) is the Jaccard loss when the first i sorted
positions are the mispredicted ones. For 0/1 errors (hard predictions) it equals 1 - IoU_c exactly.

Every class is computed at once (one batched sort of a (C, N) tensor) and absent classes are dropped with
a mask rather than a Python branch, so there is no host sync.
"""

from __future__ import annotations

import torch


def lovasz_softmax(
    probs_BC: torch.Tensor, labels_B: torch.Tensor, valid_B: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean over present classes of the Lovász extension of the Jaccard loss.

    probs_BC: (B, C, ...) class probabilities (softmax over dim 1).
    labels_B: (B, ...) int class ids in [0, C).
    valid_B:  (B, ...) bool, or None for all positions; ignored positions take no part at all.
    Returns a float32 scalar; 0 when no class is present (e.g. an empty mask).
    """
    if (
        probs_BC.dim() < 2
        or probs_BC.shape[0] != labels_B.shape[0]
        or probs_BC.shape[2:] != labels_B.shape[1:]
    ):
        raise ValueError(
            f"lovasz_softmax: probabilities {tuple(probs_BC.shape)} must be labels {tuple(labels_B.shape)} "
            "with a class axis inserted at dim 1"
        )
    if valid_B is not None and valid_B.shape != labels_B.shape:
        raise ValueError(f"lovasz_softmax: mask {tuple(valid_B.shape)} != labels {tuple(labels_B.shape)}")
    num_classes = probs_BC.shape[1]
    # (C, N) layout: each class's sort, gather and cumsum run over contiguous memory (about 2x
    # faster than sorting the columns of an (N, C) tensor on CPU).
    probs_CN = probs_BC.float().movedim(1, 0).reshape(num_classes, -1)
    classes_C1 = torch.arange(num_classes, device=labels_B.device).unsqueeze(1)
    fg_CN = (labels_B.reshape(1, -1) == classes_C1).to(probs_CN.dtype)
    valid_1N = torch.ones_like(probs_CN[:1]) if valid_B is None else valid_B.reshape(1, -1).to(probs_CN.dtype)
    fg_CN = fg_CN * valid_1N
    # The sort only decides each position's Jaccard step; it is a permutation, so doing it without
    # autograd and scattering the steps back is exact and keeps the sort, gathers and cumsums out
    # of the backward graph (only the foreground mask and the steps are saved).
    with torch.no_grad():
        # Ignored positions get error 0 and are neither foreground nor background, so the Jaccard
        # value does not move across them: their step is 0 and they change nothing.
        errors_CN = (fg_CN - probs_CN).abs() * valid_1N
        perm_CN = errors_CN.sort(dim=1, descending=True).indices
        fg_sorted_CN = fg_CN.gather(1, perm_CN)
        bg_sorted_CN = valid_1N.expand_as(fg_CN).gather(1, perm_CN) - fg_sorted_CN
        steps_sorted_CN = _lovasz_jaccard_grad(fg_sorted_CN, bg_sorted_CN)
        steps_CN = torch.empty_like(steps_sorted_CN).scatter_(1, perm_CN, steps_sorted_CN)
    # |fg - p| without abs's kink: 1 - p on foreground, p elsewhere.
    errors_CN = torch.where(fg_CN > 0, 1.0 - probs_CN, probs_CN)
    loss_C = (errors_CN * steps_CN).sum(dim=1)
    present_C = (fg_CN.sum(dim=1) > 0).to(loss_C.dtype)
    return (loss_C * present_C).sum() / present_C.sum().clamp_min(1.0)


def _lovasz_jaccard_grad(fg_sorted_CN: torch.Tensor, bg_sorted_CN: torch.Tensor) -> torch.Tensor:
    """J(i) - J(i-1) along the sorted axis (Berman et al., algorithm 1), where J(i) is the Jaccard
    loss when the first i sorted positions are the mispredicted ones:
    J(i) = 1 - (gts - fg among the first i) / (gts + bg among the first i)."""
    # float64: the steps are differences of nearby Jaccard values (~1/N apart, N = 640k voxels per
    # Occ3D sample); in float32 their rounding error would be several percent of each step.
    fg_cum_CN = fg_sorted_CN.to(torch.float64).cumsum(dim=1)
    gts_C1 = fg_cum_CN[:, -1:]
    intersection_CN = gts_C1 - fg_cum_CN
    # Union >= gts >= 1 for a present class; the clamp only keeps absent classes (masked out
    # afterwards) free of 0/0.
    union_CN = (gts_C1 + bg_sorted_CN.to(torch.float64).cumsum(dim=1)).clamp_min(1.0)
    jaccard_CN = 1.0 - intersection_CN / union_CN
    steps_CN = torch.cat([jaccard_CN[:, :1], jaccard_CN[:, 1:] - jaccard_CN[:, :-1]], dim=1)
    return steps_CN.to(fg_sorted_CN.dtype)
