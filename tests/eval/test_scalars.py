"""Flat scalar names for logs: conventions spelled out, undefined values left out."""

import pytest
import torch

from occvla.metrics import (
    MetaActionAccuracyMetric,
    OccupancyMetric,
    PlanningL2Metric,
    QAAccuracyMetric,
    to_scalars,
)


def test_planning_scalars_name_both_conventions():
    gt = torch.tensor([[[1.0 * (t + 1), 0.0] for t in range(6)]])
    pred = gt + torch.tensor([0.0, 1.0])  # 1 m everywhere: both conventions give 1.0
    metric = PlanningL2Metric()
    metric.update(pred, gt, torch.ones(1, 6, dtype=torch.bool))
    scalars = to_scalars(metric.compute())
    assert sorted(scalars) == sorted(
        [f"l2_mean_upto_{h}_m" for h in ("1s", "2s", "3s", "avg")]
        + [f"l2_at_{h}_m" for h in ("1s", "2s", "3s", "avg")]
    )
    assert list(scalars.values()) == pytest.approx([1.0] * 8)
    assert to_scalars(PlanningL2Metric().compute()) == {}  # nothing scored: nothing logged


def test_undefined_values_are_left_out():
    occ = OccupancyMetric()
    occ.update(torch.tensor([4, 17]), torch.tensor([4, 17]), torch.tensor([True, True]))
    scalars = to_scalars(occ.compute())
    assert scalars == {"occ_miou_pct": 100.0, "occ_geometric_iou_pct": 100.0, "occ_iou_car_pct": 100.0}
    qa = QAAccuracyMetric()
    qa.update(["yes"], ["no"], ["exist"], [0])
    assert to_scalars(qa.compute()) == {"qa_acc_pct": 0.0, "qa_exist_h0_pct": 0.0, "qa_exist_all_pct": 0.0}
    meta = MetaActionAccuracyMetric()
    meta.update(
        torch.tensor([0]), torch.tensor([1]), torch.tensor([0]), torch.tensor([1]), torch.tensor([False])
    )
    assert to_scalars(meta.compute())["meta_unparsed_pct"] == 100.0
    with pytest.raises(ValueError, match="no scalar names for int"):
        to_scalars(3)
