"""Each planning convention over its own frame set, on hand-built frames near a scene's end: the UniAD
row is UniAD's `PlanningMetric` (every frame in `total`, a missing waypoint adding 0 to the per-step
sums), the ST-P3 / VAD rows the mean over the frames with a full future (VAD's `fut_valid_flag`).

The official formulas are written out here from UniAD's `planning_metrics.py` and VAD's
`metric_stp3.py` (numpy, independent of the project's code): L2 = sqrt(sum_xy((pred - gt)^2 * mask));
collision at a step = the planned box hits an agent and the recorded box does not, where a missing
step's occupancy is UniAD's ignore-filled (255) raster, which the recorded box always "hits"."""

import numpy as np
import pytest
import torch

from occvla.eval.report_tables import PlanningEntry, ReportRow, planning_table
from occvla.metrics import (
    HORIZON_WAYPOINTS,
    CollisionConfig,
    CollisionConvention,
    CollisionMetric,
    PlanningL2Metric,
)
from occvla.metrics.collision import ego_collisions

T = 6
VALID_STEPS = (6, 6, 4, 1, 0)  # two full futures, then a scene's last frames: 4, 1 and 0 waypoints left
B = len(VALID_STEPS)
LANE_M = 3.5  # the recorded drive is one lane left of the plan, so only boxes placed on it hit it
LIDAR_XY = (0.94, 0.0)  # LIDAR_TOP in the ego frame (nuScenes' mounting)
BOX_AHEAD_M = 0.5  # the raster ego box sits 0.5 m ahead of the lidar
FAR = 40.0  # an agent parked here is outside every ego box and inside the 100 m raster
# (frame, step index) -> which ego an agent box covers there. Steps past a frame's future are included
# on purpose: a planned box hitting an agent at a missing step must count for nothing.
HITS = {
    (0, 1): "plan", (0, 5): "plan",
    (1, 1): "plan", (1, 3): "both",  # at step 3 the recorded ego collides too: the step is excluded
    (2, 1): "plan", (2, 5): "plan",  # step 5 is missing
    (3, 0): "plan", (3, 3): "plan",  # step 3 is missing
    (4, 1): "plan",  # missing
}


def _frames():
    g = torch.Generator().manual_seed(0)
    valid_BT = torch.tensor([[t < n for t in range(T)] for n in VALID_STEPS])
    plan_BT2 = torch.tensor([[[2.0 * (t + 1), 0.0] for t in range(T)]] * B, dtype=torch.float64)
    plan_BT2 = plan_BT2 + torch.randn(B, T, 2, generator=g, dtype=torch.float64) * 0.05
    gt_BT2 = torch.tensor([[[2.0 * (t + 1), LANE_M] for t in range(T)]] * B, dtype=torch.float64)
    gt_BT2 = gt_BT2.masked_fill(~valid_BT[..., None], 0.0)  # the prepared records' padding
    boxes = torch.tensor([FAR, FAR, 4.0, 2.0, 0.0], dtype=torch.float64).repeat(B, T, 1, 1)
    lidar_ahead = LIDAR_XY[0] + BOX_AHEAD_M
    for (b, t), which in HITS.items():
        x = 2.0 * (t + 1) + lidar_ahead
        # A 4 x 2 m car on the planned box, or a 4 x 7 m one spanning both lanes.
        boxes[b, t, 0] = torch.tensor([x, 0.0, 4.0, 2.0, 0.0] if which == "plan" else [x, LANE_M / 2, 4.0, 7.0, 0.0])
    agents_valid = torch.ones(B, T, 1, dtype=torch.bool)
    lidar_B2 = torch.tensor([LIDAR_XY] * B, dtype=torch.float64)
    return plan_BT2, gt_BT2, valid_BT, boxes, agents_valid, lidar_B2


def _official_l2_T(plan, gt, valid):
    """UniAD `compute_L2` + `update` + `compute`: masked per-step errors summed over frames / total."""
    mask = np.repeat(valid[..., None], 2, axis=-1).astype(np.float64)
    l2_BT = np.sqrt((((plan - gt) ** 2) * mask).sum(axis=-1))
    return l2_BT.sum(axis=0) / len(plan)


def _official_collision_T(valid):
    """UniAD `evaluate_coll` on the constructed scene: obj_box_col per step / total (in percent)."""
    plan_hit = np.zeros((B, T), dtype=bool)
    gt_hit = ~valid  # a missing step's occupancy is all 255: the recorded box "collides" there
    for (b, t), which in HITS.items():
        plan_hit[b, t] = True
        gt_hit[b, t] |= which == "both"
    return (plan_hit & ~gt_hit).sum(axis=0) / B * 100.0


def test_the_boxes_hit_exactly_where_the_scene_says():
    # The official formulas below are fed the constructed hits: the project's raster must see the same.
    plan, gt, _, boxes, agents_valid, lidar = _frames()
    config = CollisionConfig(CollisionConvention.UNIAD)
    on_plan = ego_collisions(plan, boxes, agents_valid, config, lidar)
    on_gt = ego_collisions(gt[:2], boxes[:2], agents_valid[:2], config, lidar[:2])  # the full-future frames
    assert on_plan.nonzero().tolist() == sorted([b, t] for b, t in HITS)
    assert on_gt.nonzero().tolist() == [[1, 3]]


def test_uniad_row_is_the_official_formula_over_every_frame_and_vad_row_the_full_future_mean():
    plan, gt, valid, boxes, agents_valid, lidar = _frames()
    l2 = PlanningL2Metric(sync=False)
    l2.update(plan, gt, valid)
    collision = CollisionMetric(CollisionConfig(CollisionConvention.UNIAD), sync=False)
    collision.update(plan, gt, valid, boxes, agents_valid, lidar)
    l2_result, col_result = l2.compute(), collision.compute()
    plan_np, gt_np, valid_np = plan.numpy(), gt.numpy(), valid.numpy()

    # UniAD: every frame in the denominator, the missing waypoints adding 0.
    official_l2_T = _official_l2_T(plan_np, gt_np, valid_np)
    official_col_T = _official_collision_T(valid_np)
    assert l2_result.num_frames_uniad == col_result.num_frames_uniad == B
    assert l2_result.l2_per_waypoint_uniad_m == pytest.approx(tuple(official_l2_T), rel=1e-12)
    assert l2_result.l2_at_horizon_m.as_tuple()[:3] == pytest.approx(
        [official_l2_T[k - 1] for k in HORIZON_WAYPOINTS], rel=1e-12)
    assert col_result.rate_per_waypoint_uniad_pct == pytest.approx(tuple(official_col_T))
    # Step 2 (1 s): frames 0, 1, 2 of 5 collide -> 60 % (not 2 of the 2 full-future frames = 100 %);
    # step 4 (2 s): only frame 1's excluded step -> 0; step 6 (3 s): frame 0 alone -> 20 %.
    assert col_result.rate_at_horizon_pct.as_tuple()[:3] == pytest.approx((60.0, 0.0, 20.0))

    # VAD / ST-P3: the frames with all 6 waypoints only (VAD's fut_valid_flag), mean over steps <= T.
    full = valid_np.all(axis=1)
    assert l2_result.num_frames == col_result.num_frames == int(full.sum()) == 2
    l2_full_BT = np.linalg.norm(plan_np[full] - gt_np[full], axis=-1)
    assert l2_result.l2_mean_upto_horizon_m.as_tuple()[:3] == pytest.approx(
        [l2_full_BT[:, :k].mean() for k in HORIZON_WAYPOINTS], rel=1e-12)
    col_full_BT = np.zeros((2, T))
    col_full_BT[0, [1, 5]] = col_full_BT[1, 1] = 100.0  # frame 1's step 3 is excluded (the record collides)
    assert col_result.rate_mean_of_steps_upto_horizon_pct.as_tuple()[:3] == pytest.approx(
        [col_full_BT[:, :k].mean() for k in HORIZON_WAYPOINTS])
    assert col_result.rate_any_upto_horizon_pct.as_tuple()[:3] == pytest.approx((100.0, 100.0, 100.0))
    # The two frame sets give different numbers here: the test can tell them apart.
    assert l2_result.l2_at_horizon_m.at_1s != pytest.approx(l2_full_BT[:, 1].mean(), rel=1e-3)


def test_missing_steps_never_count_even_without_the_ground_truth_exclusion():
    plan, gt, valid, boxes, agents_valid, lidar = _frames()
    counted = CollisionMetric(CollisionConfig(CollisionConvention.UNIAD, exclude_steps_where_gt_collides=False))
    counted.update(plan, gt, valid, boxes, agents_valid, lidar)
    result = counted.compute()
    # Every valid hit counts now (frame 1's step 3 too); the missing steps' hits still do not.
    assert result.rate_per_waypoint_uniad_pct == pytest.approx((20.0, 60.0, 0.0, 20.0, 0.0, 20.0))


def test_nan_padding_at_missing_steps_changes_nothing():
    plan, gt, valid, boxes, agents_valid, lidar = _frames()
    reference_l2, reference_col = PlanningL2Metric(sync=False), CollisionMetric(CollisionConfig(CollisionConvention.UNIAD))
    reference_l2.update(plan, gt, valid)
    reference_col.update(plan, gt, valid, boxes, agents_valid, lidar)
    padded_gt = gt.masked_fill(~valid[..., None], float("nan"))
    l2, col = PlanningL2Metric(sync=False), CollisionMetric(CollisionConfig(CollisionConvention.UNIAD))
    l2.update(plan, padded_gt, valid)
    col.update(plan, padded_gt, valid, boxes, agents_valid, lidar)
    assert l2.compute() == reference_l2.compute() and col.compute() == reference_col.compute()
    with pytest.raises(ValueError, match="gt_BT2 holds non-finite values at valid future waypoints"):
        l2.update(plan, padded_gt, torch.ones(B, T, dtype=torch.bool))


def test_the_caption_names_each_rows_frame_set_and_size():
    plan, gt, valid, boxes, agents_valid, lidar = _frames()
    l2 = PlanningL2Metric(sync=False)
    l2.update(plan, gt, valid)
    collision = CollisionMetric(CollisionConfig(CollisionConvention.UNIAD), sync=False)
    collision.update(plan, gt, valid, boxes, agents_valid, lidar)
    table = planning_table([ReportRow("A", (PlanningEntry(l2.compute(), collision.compute()),))])
    caption = next(line for line in table.splitlines() if line.startswith("Frames scored"))
    assert caption == (
        "Frames scored: 'ST-P3: mean over waypoints up to T' 2 frames, the frames with all 6 future waypoints "
        "(VAD's fut_valid_flag); 'UniAD: at waypoint T' 5 frames, every evaluated key frame (UniAD's "
        "PlanningMetric: a missing waypoint adds 0 to the L2 and collision sums and the frame stays in the "
        "denominator); 'any collision up to T' 2 frames, the frames with all 6 future waypoints (VAD's "
        "fut_valid_flag).")
