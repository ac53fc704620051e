"""Planning L2 in both conventions on a hand-computed trajectory pair."""

import dataclasses
import math

import pytest
import torch

from occvla.metrics import PlanningL2Metric, l2_at_horizon, l2_mean_upto_horizon

# Ground truth: straight ahead at 1 m per 0.5 s step.
GT_T2 = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 0.0], [6.0, 0.0]])
# Prediction offsets chosen as 3-4-5 triangles so each per-waypoint error is exact:
# |(0.06, 0.08)| = 0.1, |(0.3, 0.4)| = 0.5, |(0.12, 0.16)| = 0.2, |(0.6, 0.8)| = 1.0,
# |(0.24, 0.32)| = 0.4, |(1.8, 2.4)| = 3.0
OFFSETS_T2 = torch.tensor([[0.06, 0.08], [0.3, 0.4], [0.12, 0.16], [0.6, 0.8], [0.24, 0.32], [1.8, 2.4]])
ERRORS_T = (0.1, 0.5, 0.2, 1.0, 0.4, 3.0)


def test_pure_functions_on_the_hand_case():
    l2_T = torch.tensor(ERRORS_T)
    # UniAD: the error at waypoints 2, 4, 6.
    assert [float(l2_at_horizon(l2_T, k)) for k in (2, 4, 6)] == pytest.approx([0.5, 1.0, 3.0])
    # ST-P3: (0.1+0.5)/2 = 0.3; (0.1+0.5+0.2+1.0)/4 = 0.45; (1.8+0.4+3.0)/6 = 5.2/6.
    assert [float(l2_mean_upto_horizon(l2_T, k)) for k in (2, 4, 6)] == pytest.approx([0.3, 0.45, 5.2 / 6])
    with pytest.raises(ValueError, match="outside"):
        l2_at_horizon(l2_T, 7)
    with pytest.raises(ValueError, match="outside"):
        l2_mean_upto_horizon(l2_T, 0)


def test_metric_reports_both_conventions_each_over_its_frame_set():
    pred = torch.stack([GT_T2 + OFFSETS_T2, GT_T2 + 100.0])
    gt = torch.stack([GT_T2, GT_T2])
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[1, 5] = False  # frame 1's scene ends before 3 s: outside ST-P3's frame set, inside UniAD's
    metric = PlanningL2Metric()
    metric.update(pred, gt, valid)
    r = metric.compute()
    assert r.num_frames == 1 and r.num_frames_skipped == 1 and r.num_frames_uniad == 2
    # ST-P3, frame 0 alone: avg = (0.3 + 0.45 + 0.866667) / 3 = 0.538889
    assert r.l2_mean_upto_horizon_m.as_tuple() == pytest.approx(
        (0.3, 0.45, 5.2 / 6, (0.3 + 0.45 + 5.2 / 6) / 3)
    )
    assert r.l2_per_waypoint_m == pytest.approx(ERRORS_T)
    # UniAD, both frames: frame 1 is 100 * sqrt(2) off at its 5 waypoints and adds 0 at the missing 6th.
    off = 100.0 * math.sqrt(2.0)
    assert r.l2_per_waypoint_uniad_m == pytest.approx([(e + off) / 2 for e in ERRORS_T[:5]] + [3.0 / 2])
    assert r.l2_at_horizon_m.as_tuple()[:3] == pytest.approx(((0.5 + off) / 2, (1.0 + off) / 2, 1.5))


def test_dataset_mean_pools_frames_across_updates():
    metric = PlanningL2Metric()
    metric.update((GT_T2 + OFFSETS_T2)[None], GT_T2[None], torch.ones(1, 6, dtype=torch.bool))
    metric.update(GT_T2[None].clone(), GT_T2[None], torch.ones(1, 6, dtype=torch.bool))  # zero error
    r = metric.compute()
    assert r.num_frames == 2
    assert r.l2_at_horizon_m.at_3s == pytest.approx(1.5)  # (3.0 + 0) / 2
    metric.reset()
    assert metric.compute().l2_at_horizon_m is None


def test_an_empty_frame_set_gives_none_not_zero():
    metric = PlanningL2Metric()
    r = metric.compute()
    assert r.l2_mean_upto_horizon_m is None and r.l2_at_horizon_m is None and r.num_frames_uniad == 0
    # A scene's last key frame (no future at all) is in UniAD's frame set only, adding 0 at every step.
    metric.update(GT_T2[None], GT_T2[None], torch.zeros(1, 6, dtype=torch.bool))
    r = metric.compute()
    assert r.l2_mean_upto_horizon_m is None and r.num_frames == 0 and r.num_frames_skipped == 1
    assert r.l2_at_horizon_m.as_tuple() == (0.0, 0.0, 0.0, 0.0) and r.num_frames_uniad == 1


def test_padding_at_missing_steps_is_allowed_but_nan_at_a_valid_step_is_an_error():
    metric = PlanningL2Metric()
    pred = torch.stack([GT_T2, GT_T2.clone()])
    pred[1, 5] = math.nan
    valid = torch.tensor([[True] * 6, [True] * 5 + [False]])
    metric.update(pred, torch.stack([GT_T2, GT_T2]), valid)
    assert metric.compute().num_frames == 1 and metric.compute().l2_at_horizon_m.at_3s == 0.0
    valid[1, 5] = True
    with pytest.raises(ValueError, match="pred_BT2 holds non-finite values at valid future waypoints"):
        metric.update(pred, torch.stack([GT_T2, GT_T2]), valid)


def test_bad_shapes_name_the_argument():
    metric = PlanningL2Metric()
    with pytest.raises(ValueError, match=r"pred_BT2 must have shape \(B, 6, 2\)"):
        metric.update(torch.zeros(1, 5, 2), torch.zeros(1, 6, 2), torch.ones(1, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match="future_valid_BT must be bool"):
        metric.update(torch.zeros(1, 6, 2), torch.zeros(1, 6, 2), torch.ones(1, 6))


def test_the_st_p3_mean_is_per_frame_and_results_are_frozen():
    # Three frames with different errors: the mean runs over each frame's own waypoints (a mean over
    # the frames instead would give one value per waypoint).
    l2 = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [0.0] * 6, [2.0] * 6])
    torch.testing.assert_close(l2_mean_upto_horizon(l2, 2), torch.tensor([1.5, 0.0, 2.0]))
    metric = PlanningL2Metric(sync=False)
    metric.update(torch.zeros(1, 6, 2), torch.ones(1, 6, 2), torch.ones(1, 6, dtype=torch.bool))
    result = metric.compute()
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.num_frames = 0  # results are shared by the report, the JSON and the tables
