"""Kinematic planning baselines of the demo report: hand-computed rollouts, scored by the planning metric."""

import pytest
import torch

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.eval.baselines import BaselineL2, constant_velocity_BT2, render_baselines_table, stand_still_BT2
from occvla.metrics.planning import PlanningL2Metric


def test_constant_velocity_and_stand_still_hand_case():
    velocity_B2 = torch.tensor([[2.0, 0.0], [0.0, -4.0]])
    cv_BT2 = constant_velocity_BT2(velocity_B2)
    assert cv_BT2.shape == (2, FUTURE_STEPS, 2)
    assert cv_BT2[0, :, 0].tolist() == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # 2 m/s x 0.5 s steps
    assert cv_BT2[1, -1].tolist() == pytest.approx([0.0, -4.0 * FUTURE_STEPS * KEYFRAME_DT_S])
    assert torch.equal(stand_still_BT2(velocity_B2), torch.zeros(2, FUTURE_STEPS, 2))


def test_baselines_scored_by_the_planning_metric_and_rendered():
    # Truth: 2 m/s forward plus a constant 0.5 m lateral offset -> constant velocity is 0.5 m off at
    # every waypoint; standing still is off by sqrt((2 t)^2 + 0.25).
    velocity_B2 = torch.tensor([[2.0, 0.0]])
    truth_BT2 = constant_velocity_BT2(velocity_B2) + torch.tensor([0.0, 0.5])
    valid_BT = torch.ones(1, FUTURE_STEPS, dtype=torch.bool)
    results = {}
    for name, plan in (("cv", constant_velocity_BT2), ("still", stand_still_BT2)):
        metric = PlanningL2Metric(sync=False)
        metric.update(plan(velocity_B2), truth_BT2, valid_BT)
        results[name] = metric.compute()
    assert results["cv"].l2_at_horizon_m.as_tuple() == pytest.approx((0.5, 0.5, 0.5, 0.5))
    assert results["still"].l2_at_horizon_m.at_3s == pytest.approx((6.0**2 + 0.25) ** 0.5)
    table = render_baselines_table("model", results["cv"], [BaselineL2("stand still", results["still"])])
    rows = table.splitlines()
    assert rows[0].endswith("| L2 Avg. (m) | frames (UniAD) | ST-P3 Avg. (m) | frames (ST-P3) |")
    assert rows[2] == "| model | 0.50 | 0.50 | 0.50 | 0.50 | 1 | 0.50 | 1 |"
    assert rows[3].startswith("| stand still | 2.06 | 4.03 | 6.02 |")


def test_baselines_table_counts_each_frame_set_and_marks_an_empty_one():
    # A frame with 4 of 6 waypoints: in UniAD's frame set (its at-T values), not in ST-P3's.
    velocity_B2 = torch.tensor([[2.0, 0.0]])
    truth_BT2 = constant_velocity_BT2(velocity_B2) + torch.tensor([0.0, 0.5])
    metric = PlanningL2Metric(sync=False)
    metric.update(constant_velocity_BT2(velocity_B2), truth_BT2, torch.tensor([[True] * 4 + [False] * 2]))
    row = render_baselines_table("model", metric.compute(), []).splitlines()[2]
    assert row == "| model | 0.50 | 0.50 | 0.00 | 0.33 | 1 | - | 0 |"
