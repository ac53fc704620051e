"""Occ3D-nuScenes semantic occupancy mIoU (official semantics) and geometric IoU.

Shape legend: B frames, X/Y/Z voxel grid (200 x 200 x 16 for Occ3D; any grid works).

Official semantics (Occ3D / CVPR 2023 occupancy challenge `Metric_mIoU`):
  * only voxels inside the evaluation mask count (the camera mask, `mask_camera`, by default);
  * one 18 x 18 confusion matrix (rows = ground truth, columns = prediction) summed over the
    whole dataset — not a per-frame average;
  * IoU_c = TP_c / (TP_c + FP_c + FN_c);
  * mIoU = mean over classes 0..16 (`OCC_MIOU_CLASSES`: "others" included, "free" excluded),
    skipping every class whose union TP + FP + FN is 0 (the official code gets NaN and takes a
    nanmean). A class absent from both ground truth and prediction is never scored 1.
Geometric IoU: occupied (any class but free) vs free, inside the same mask, from the same matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from occvla.constants import NUM_OCC_CLASSES, OCC_FREE_CLASS, OCC_MIOU_CLASSES
from occvla.metrics.accumulator import PERCENT, SumAccumulator


def confusion_matrix(
    pred: torch.Tensor, gt: torch.Tensor, num_classes: int, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """(num_classes, num_classes) int64 counts, rows = gt class, columns = predicted class.

    With `mask`, only voxels where it is True count. Masked-out voxels go to one extra overflow bin
    instead of being gathered with boolean indexing, which is ~5x slower on full Occ3D grids; int32
    pair ids are exact for any class count below 46341 and halve the memory traffic of int64.
    """
    pair_ids = gt.to(torch.int32) * num_classes + pred.to(torch.int32)
    overflow = num_classes * num_classes
    if mask is not None:
        pair_ids = torch.where(mask, pair_ids, overflow)
    counts = torch.bincount(pair_ids.reshape(-1), minlength=overflow + 1)
    return counts[:overflow].reshape(num_classes, num_classes)


def iou_per_class(confusion_CC: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(IoU (C,) float64, union (C,) int64) from a gt x pred confusion matrix; IoU is 0 where union is 0."""
    tp = confusion_CC.diagonal()
    union = confusion_CC.sum(dim=0) + confusion_CC.sum(dim=1) - tp
    iou = tp.double() / union.clamp(min=1).double()
    return iou, union


def geometric_iou(confusion_CC: torch.Tensor, free_class: int) -> float | None:
    """Occupied-vs-free IoU in [0, 1]; None when no voxel is occupied in ground truth or prediction."""
    occupied = torch.ones(confusion_CC.shape[0], dtype=torch.bool)
    occupied[free_class] = False
    tp = confusion_CC[occupied][:, occupied].sum()
    fn = confusion_CC[occupied][:, ~occupied].sum()
    fp = confusion_CC[~occupied][:, occupied].sum()
    union = int(tp + fn + fp)
    return None if union == 0 else float(tp) / union


@dataclass(frozen=True)
class OccupancyResult:
    """IoUs in percent. `iou_pct_by_class[c]` is None where class c's union is 0 (not scored)."""

    miou_pct: float | None  # None when no class in OCC_MIOU_CLASSES has a non-empty union
    iou_pct_by_class: tuple[float | None, ...]  # all classes, free included (free is not in mIoU)
    miou_classes_scored: tuple[int, ...]  # the classes mIoU averaged over
    geometric_iou_pct: float | None
    confusion: tuple[tuple[int, ...], ...]  # rows = ground truth, columns = prediction
    num_voxels: int  # voxels inside the mask, summed over frames


class OccupancyMetric(SumAccumulator):
    """update(pred, gt, mask) with class-id tensors of one shape and a bool mask of the same shape."""

    def __init__(
        self,
        num_classes: int = NUM_OCC_CLASSES,
        free_class: int = OCC_FREE_CLASS,
        miou_classes: tuple[int, ...] = OCC_MIOU_CLASSES,
        process_group=None,
        sync: bool = True,
    ) -> None:
        super().__init__(process_group, sync)
        if not 0 <= free_class < num_classes:
            raise ValueError(f"free_class must be in [0, {num_classes}), got {free_class}")
        if not miou_classes or any(not 0 <= c < num_classes for c in miou_classes):
            raise ValueError(
                f"miou_classes must be a non-empty subset of [0, {num_classes}), got {miou_classes}"
            )
        self.num_classes = num_classes
        self.free_class = free_class
        self.miou_classes = tuple(miou_classes)
        self._add_state("confusion_CC", torch.zeros(num_classes, num_classes, dtype=torch.int64))

    def update(self, pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> None:
        if pred.shape != gt.shape or mask.shape != gt.shape:
            raise ValueError(
                f"pred {tuple(pred.shape)}, gt {tuple(gt.shape)} and mask {tuple(mask.shape)} must have one shape"
            )
        if mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor, got {mask.dtype}")
        for name, t in (("pred", pred), ("gt", gt)):
            if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
                raise ValueError(f"{name} must hold integer class ids, got {t.dtype}")
        self._follow(gt.device)
        for name, t in (("pred", pred), ("gt", gt)):
            self._check_ids_inside_mask(name, t, mask)
        self._states["confusion_CC"] += confusion_matrix(pred, gt, self.num_classes, mask)

    def _check_ids_inside_mask(self, name: str, ids: torch.Tensor, mask: torch.Tensor) -> None:
        if not ids.numel():
            return
        low, high = torch.aminmax(ids)
        if int(low) >= 0 and int(high) < self.num_classes:
            return  # the common case, without gathering the masked voxels
        inside = ids[mask]  # out-of-range ids (e.g. an ignore value) are allowed outside the mask
        if inside.numel() and (int(inside.min()) < 0 or int(inside.max()) >= self.num_classes):
            raise ValueError(
                f"{name} holds class ids outside [0, {self.num_classes}) inside the mask "
                f"(min {int(inside.min())}, max {int(inside.max())})"
            )

    def compute(self) -> OccupancyResult:
        confusion = self._reduced_states()["confusion_CC"]
        iou, union = iou_per_class(confusion)
        iou_pct = tuple(
            float(iou[c]) * PERCENT if int(union[c]) > 0 else None for c in range(self.num_classes)
        )
        scored = tuple(c for c in self.miou_classes if int(union[c]) > 0)
        miou = sum(iou_pct[c] for c in scored) / len(scored) if scored else None
        geo = geometric_iou(confusion, self.free_class)
        return OccupancyResult(
            miou_pct=miou,
            iou_pct_by_class=iou_pct,
            miou_classes_scored=scored,
            geometric_iou_pct=None if geo is None else geo * PERCENT,
            confusion=tuple(tuple(int(v) for v in row) for row in confusion),
            num_voxels=int(confusion.sum()),
        )


def upsample_to_grid(labels_BXYZ: torch.Tensor, grid_xyz: tuple[int, int, int]) -> torch.Tensor:
    """Nearest-neighbour upsampling of class ids from a coarser model grid to `grid_xyz`.

    The official metric is defined at the label resolution (200 x 200 x 16 for Occ3D): a model that
    predicts a coarser grid is scored by repeating each of its voxels over the label voxels it
    covers. Each axis must divide exactly.
    """
    if labels_BXYZ.ndim != 4:
        raise ValueError(f"labels_BXYZ must have shape (B, X, Y, Z), got {tuple(labels_BXYZ.shape)}")
    out = labels_BXYZ
    for axis, (have, want) in enumerate(zip(labels_BXYZ.shape[1:], grid_xyz, strict=True), start=1):
        if want % have:
            raise ValueError(f"grid axis {axis - 1}: {want} voxels is not a multiple of the model's {have}")
        out = out.repeat_interleave(want // have, dim=axis)
    return out
