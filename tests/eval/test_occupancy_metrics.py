"""Occ3D mIoU with the official semantics, on hand cases and on a real Occ3D-nuScenes label.

The real label is `<repo>/../shared/data/occ3d-sample/labels.npz`: nuScenes sample
29796060110c4163b07f06eff4af0753, the sample file published with the CVPR 2023 3D Occupancy
Prediction Challenge (repository CVPR2023-3D-Occupancy-Prediction,
data/29796060110c4163b07f06eff4af0753/labels.npz). Occ3D-nuScenes derives from nuScenes
(CC BY-NC-SA 4.0; research use with attribution).
"""

from pathlib import Path

import numpy as np
import pytest
import torch

from occvla.constants import OCC_FREE_CLASS, OCC_GRID_SHAPE
from occvla.metrics import OccupancyMetric

SAMPLE_LABEL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "occ3d-sample" / "labels.npz"
CAR, BUS, OTHERS, DRIVEABLE, TRUCK, VEGETATION = 4, 3, 0, 11, 10, 16


def _score(gt, pred, mask):
    metric = OccupancyMetric()
    metric.update(
        torch.tensor(pred)[None], torch.tensor(gt)[None], torch.tensor(mask, dtype=torch.bool)[None]
    )
    return metric.compute()


# Eight voxels, the last outside the camera mask.
GT = [CAR, CAR, CAR, DRIVEABLE, DRIVEABLE, OCC_FREE_CLASS, OCC_FREE_CLASS, BUS]
PRED = [CAR, CAR, DRIVEABLE, DRIVEABLE, DRIVEABLE, OCC_FREE_CLASS, CAR, OTHERS]
MASK = [1, 1, 1, 1, 1, 1, 1, 0]


def test_absent_classes_are_skipped_and_masked_voxels_excluded():
    r = _score(GT, PRED, MASK)
    # car: TP 2 (v0, v1), FN 1 (v2 -> driveable), FP 1 (v6 free -> car): 2 / 4 = 50 %.
    # driveable: TP 2 (v3, v4), FP 1 (v2): 2 / 3 = 66.67 %.
    # free: TP 1, FN 1 -> 50 %, reported but outside mIoU. Every other class: union 0 -> None.
    assert r.iou_pct_by_class[CAR] == pytest.approx(50.0)
    assert r.iou_pct_by_class[DRIVEABLE] == pytest.approx(200 / 3)
    assert r.iou_pct_by_class[OCC_FREE_CLASS] == pytest.approx(50.0)
    assert [c for c, v in enumerate(r.iou_pct_by_class) if v is not None] == [CAR, DRIVEABLE, OCC_FREE_CLASS]
    # mIoU over the two scored classes: (50 + 66.67) / 2 = 58.33. Scoring the 15 absent classes as
    # 1 would give (0.5 + 0.667 + 15) / 17 = 95.1 %; we must not.
    assert r.miou_classes_scored == (CAR, DRIVEABLE)
    assert r.miou_pct == pytest.approx((50.0 + 200 / 3) / 2)
    # Geometric: occupied GT v0-v4, occupied pred v0-v4 + v6 -> TP 5, FP 1: 5 / 6.
    assert r.geometric_iou_pct == pytest.approx(500 / 6)
    assert r.num_voxels == 7
    # Without the mask, v7 (bus predicted as others) would add two scored classes at IoU 0:
    # (50 + 66.67 + 0 + 0) / 4 = 29.17.
    unmasked = _score(GT, PRED, [1] * 8)
    assert unmasked.miou_pct == pytest.approx((50.0 + 200 / 3) / 4)
    assert unmasked.iou_pct_by_class[BUS] == 0.0 and unmasked.iou_pct_by_class[OTHERS] == 0.0


def test_confusion_is_summed_over_the_dataset_not_averaged_per_frame():
    metric = OccupancyMetric()
    ones = torch.ones(1, 3, dtype=torch.bool)
    metric.update(torch.tensor([[CAR, 17, 17]]), torch.tensor([[CAR, 17, 17]]), ones)  # frame mIoU 100
    metric.update(torch.tensor([[DRIVEABLE] * 3]), torch.tensor([[CAR] * 3]), ones)  # frame mIoU 0
    r = metric.compute()
    # Dataset: car TP 1, FN 3 -> 25 %; driveable FP 3 -> 0 %. mIoU = 12.5 (per-frame mean would be 50).
    assert r.miou_pct == pytest.approx(12.5)
    assert r.confusion[CAR][CAR] == 1 and r.confusion[CAR][DRIVEABLE] == 3  # rows = ground truth


def test_empty_and_bad_input():
    metric = OccupancyMetric()
    assert metric.compute().miou_pct is None
    with pytest.raises(ValueError, match="outside"):
        metric.update(torch.tensor([18]), torch.tensor([0]), torch.tensor([True]))
    with pytest.raises(ValueError, match="mask must be a bool"):
        metric.update(torch.tensor([1]), torch.tensor([0]), torch.tensor([1]))
    with pytest.raises(ValueError, match="one shape"):
        metric.update(torch.tensor([1, 2]), torch.tensor([0]), torch.tensor([True]))
    # Ids outside the mask are never looked at (e.g. a 255 ignore value).
    metric.update(torch.tensor([255, 4]), torch.tensor([4, 4]), torch.tensor([False, True]))
    assert metric.compute().miou_pct == 100.0


def _load_sample():
    with np.load(SAMPLE_LABEL) as data:
        semantics, mask_camera = data["semantics"], data["mask_camera"].astype(bool)
    assert semantics.shape == OCC_GRID_SHAPE
    return semantics, mask_camera


# Class counts inside mask_camera of the real sample (43,355 voxels), measured once with
# np.bincount(semantics[mask_camera]) and pinned here:
SAMPLE_MASKED_COUNTS = [118, 60, 0, 874, 1584, 0, 83, 0, 0, 0, 0, 5933, 0, 2352, 785, 3030, 8045, 20491]
SAMPLE_PRESENT = (0, 1, 3, 4, 6, 11, 13, 14, 15, 16)


def test_real_label_against_itself_scores_100_over_present_classes_only():
    semantics, mask = _load_sample()
    assert np.bincount(semantics[mask], minlength=18).tolist() == SAMPLE_MASKED_COUNTS
    sem = torch.from_numpy(semantics)[None]  # uint8, as stored in labels.npz
    metric = OccupancyMetric()
    metric.update(sem, sem, torch.from_numpy(mask)[None])
    r = metric.compute()
    assert r.miou_pct == 100.0 and r.geometric_iou_pct == 100.0
    assert r.miou_classes_scored == SAMPLE_PRESENT  # bicycle, construction vehicle, ... are skipped
    assert all(r.iou_pct_by_class[c] is None for c in (2, 5, 7, 8, 9, 10, 12))
    assert r.num_voxels == 43_355


def test_real_label_against_a_perturbed_copy_gives_the_hand_computed_miou():
    semantics, mask = _load_sample()
    pred = semantics.copy()
    # (a) The first 100 camera-visible car voxels (C order) predicted as truck, absent from GT.
    car_idx = np.argwhere((semantics == CAR) & mask)[:100]
    pred[tuple(car_idx.T)] = TRUCK
    # (b) The first 50 camera-visible free voxels predicted as vegetation.
    free_idx = np.argwhere((semantics == OCC_FREE_CLASS) & mask)[:50]
    pred[tuple(free_idx.T)] = VEGETATION
    # (c) Every voxel outside the camera mask predicted as bus: must change nothing.
    pred[~mask] = BUS
    metric = OccupancyMetric()
    metric.update(
        torch.from_numpy(pred.astype(np.int64))[None],
        torch.from_numpy(semantics.astype(np.int64))[None],
        torch.from_numpy(mask)[None],
    )
    r = metric.compute()
    # car: TP 1584 - 100 = 1484, FN 100 -> 1484 / 1584 = 93.687 %.
    # truck: FP 100, no GT -> union 100 -> IoU 0, and now it IS scored (11 classes).
    # vegetation: TP 8045, FP 50 -> 8045 / 8095 = 99.382 %. Eight other present classes: 100 %.
    # mIoU = (8 * 100 + 93.687 + 99.382 + 0) / 11 = 90.279 %.
    assert r.iou_pct_by_class[CAR] == pytest.approx(1484 / 1584 * 100)
    assert r.iou_pct_by_class[TRUCK] == 0.0
    assert r.iou_pct_by_class[VEGETATION] == pytest.approx(8045 / 8095 * 100)
    assert r.miou_classes_scored == tuple(sorted(SAMPLE_PRESENT + (TRUCK,)))
    assert r.miou_pct == pytest.approx((800 + 1484 / 1584 * 100 + 8045 / 8095 * 100) / 11)
    assert r.miou_pct == pytest.approx(90.279, abs=1e-3)
    # Geometric: occupied GT = 43355 - 20491 = 22864; car->truck stays occupied; 50 free voxels
    # become occupied (FP) -> 22864 / 22914 = 99.782 %.
    assert r.geometric_iou_pct == pytest.approx(22864 / 22914 * 100)


def test_upsampling_a_coarse_prediction_to_the_label_grid():
    from occvla.metrics.occupancy import upsample_to_grid

    coarse = torch.tensor([[[[1, 2]], [[3, 4]]]])  # (1, 2, 1, 2)
    fine = upsample_to_grid(coarse, (4, 2, 4))
    assert fine.shape == (1, 4, 2, 4)
    assert fine[0, :, 0, :].tolist() == [[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 4, 4], [3, 3, 4, 4]]
    assert torch.equal(fine[0, :, 0], fine[0, :, 1])
    with pytest.raises(ValueError, match="not a multiple"):
        upsample_to_grid(coarse, (3, 2, 4))
