"""Lovász-softmax loss (Berman, Rannen Triki, Blaschko, CVPR 2018): a convex surrogate of the
per-class Jaccard loss 1 - IoU, averaged over the classes present in the labels.

Shape legend: B batch, C classes, N flattened positions (any trailing spatial axes, e.g. X, Y, Z).

For class c with foreground indicator fg and errors m = |fg - p_c|, the loss is the Lovász
extension of the Jaccard loss evaluated at m: sort m in decreasing order and take
sum_i m_(i) * (J(i) - J(i-1)), where J(i) is the Jaccard loss when the first i sorted
positions are the mispredicted ones. For 0/1 errors (hard predictions) it equals 1 - IoU_c exactly.

Every class is computed at once (one sort of an (N, C) tensor) and absent classes are dropped with
a mask rather than a Python branch, so there is no host sync.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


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
    probs_NC = probs_BC.float().movedim(1, -1).reshape(-1, num_classes)
    fg_NC = F.one_hot(labels_B.reshape(-1).long(), num_classes).float()
    valid_N1 = (
        torch.ones_like(probs_NC[:, :1]) if valid_B is None else valid_B.reshape(-1, 1).to(probs_NC.dtype)
    )
    fg_NC = fg_NC * valid_N1
    # Ignored positions get error 0 and count neither as foreground nor background below, so
    # they change nothing: after sorting they sit with the other zero errors, which add 0.
    errors_NC = (fg_NC - probs_NC).abs() * valid_N1
    errors_sorted_NC, perm_NC = errors_NC.sort(dim=0, descending=True)
    fg_sorted_NC = fg_NC.gather(0, perm_NC)
    bg_sorted_NC = valid_N1.expand_as(fg_NC).gather(0, perm_NC) - fg_sorted_NC
    grad_NC = _lovasz_jaccard_grad(fg_sorted_NC, bg_sorted_NC)
    loss_C = (errors_sorted_NC * grad_NC).sum(dim=0)
    present_C = (fg_NC.sum(dim=0) > 0).to(loss_C.dtype)
    return (loss_C * present_C).sum() / present_C.sum().clamp_min(1.0)


def _lovasz_jaccard_grad(fg_sorted_NC: torch.Tensor, bg_sorted_NC: torch.Tensor) -> torch.Tensor:
    """J(i) - J(i-1) along the sorted axis (Berman et al., algorithm 1), where J(i) is the Jaccard
    loss when the first i sorted positions are the mispredicted ones:
    J(i) = 1 - (gts - fg among the first i) / (gts + bg among the first i)."""
    gts_C = fg_sorted_NC.sum(dim=0)
    intersection_NC = gts_C - fg_sorted_NC.cumsum(dim=0)
    # Union >= gts >= 1 for a present class; the clamp only keeps absent classes (masked out
    # afterwards) free of 0/0.
    union_NC = (gts_C + bg_sorted_NC.cumsum(dim=0)).clamp_min(1.0)
    jaccard_NC = 1.0 - intersection_NC / union_NC
    return torch.cat([jaccard_NC[:1], jaccard_NC[1:] - jaccard_NC[:-1]], dim=0)
