"""Collision rate: exact oriented-box overlap, headings from the trajectory, and the conventions."""

import math

import pytest
import torch

from occvla.eval.metrics import CollisionConfig, CollisionMetric, collate_future_agents
from occvla.eval.metrics.boxes import box_corners, boxes_overlap, headings_from_trajectory
from occvla.eval.metrics.collision import ego_collisions

FAR_AWAY = 1000.0
CAR_LENGTH, CAR_WIDTH = 4.0, 1.8


def _square(cx, cy, side, yaw):
    t = torch.tensor
    return box_corners(t([cx, cy]), t(side), t(side), t(yaw))


def test_separating_axes_reject_a_diamond_whose_bounding_boxes_overlap():
    a = _square(0.0, 0.0, 2.0, 0.0)  # [-1, 1]^2
    # A 45-degree square of side 2 centred at (c, c) has corners (c +- sqrt2, c) and (c, c +- sqrt2);
    # its edge facing A lies on x + y = 2c - sqrt2. A's nearest corner (1, 1) has x + y = 2.
    # c = 2.0: edge at 2.586 > 2 -> disjoint, although the axis-aligned bounding boxes
    # ([0.586, 3.414]^2 vs [-1, 1]^2) overlap. c = 1.6: edge at 1.786 < 2 -> (1, 1) is inside.
    assert not bool(boxes_overlap(a, _square(2.0, 2.0, 2.0, math.pi / 4)))
    assert bool(boxes_overlap(a, _square(1.6, 1.6, 2.0, math.pi / 4)))
    # Touching edges share no area.
    assert not bool(boxes_overlap(a, _square(2.0, 0.0, 2.0, 0.0)))
    assert bool(boxes_overlap(a, _square(1.99, 0.0, 2.0, 0.0)))


def test_headings_follow_the_direction_of_travel_and_hold_when_standing():
    traj = torch.tensor([[[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0]]])
    yaw = headings_from_trajectory(traj, min_motion_m=0.05)
    assert yaw[0].tolist() == pytest.approx([0.0, math.pi / 2, math.pi / 2, math.pi, math.pi, math.pi])


def _straight(step_m, lateral_m=0.0):
    return torch.tensor([[step_m * (t + 1), lateral_m] for t in range(6)])


def _agents_at(step_to_box, n_steps=6):
    """(1, 6, 1, 5) boxes: the given box at the given steps, far away elsewhere; all valid."""
    boxes = torch.tensor([[FAR_AWAY, FAR_AWAY, CAR_LENGTH, CAR_WIDTH, 0.0]] * n_steps)
    for step, box in step_to_box.items():
        boxes[step] = torch.tensor(box)
    return boxes[None, :, None, :], torch.ones(1, n_steps, 1, dtype=torch.bool)


def test_a_collision_at_1_5_s_counts_for_st_p3_but_not_for_uniad():
    # Planned: straight at 2 m per step (x = 2, 4, ..., 12). Recorded: the same, one lane left
    # (y = 3.5), so the recorded trajectory never collides. A car sits at (6, 0) only at step 3
    # (t = 1.5 s): the planned ego box overlaps it there and nowhere else -> c = [0, 0, 1, 0, 0, 0].
    boxes_collide, valid = _agents_at({2: (6.0, 0.0, CAR_LENGTH, CAR_WIDTH, 0.0)})
    boxes_clear, _ = _agents_at({})
    pred = torch.stack([_straight(2.0), _straight(2.0)])
    gt = torch.stack([_straight(2.0, 3.5), _straight(2.0, 3.5)])
    metric = CollisionMetric()
    # Frame 0 collides at step 3; frame 1 never does. N_f = 2.
    metric.update(
        pred,
        gt,
        torch.ones(2, 6, dtype=torch.bool),
        torch.cat([boxes_collide, boxes_clear]),
        valid.repeat(2, 1, 1),
    )
    r = metric.compute()
    assert r.rate_per_waypoint_pct == pytest.approx((0.0, 0.0, 50.0, 0.0, 0.0, 0.0))
    # UniAD (rate at waypoints 2, 4, 6): no collision at any reported horizon.
    assert r.rate_at_horizon_pct.as_tuple() == pytest.approx((0.0, 0.0, 0.0, 0.0))
    # ST-P3 (mean of per-step rates): 1 s = mean(0, 0) = 0; 2 s = (0+0+50+0)/4 = 12.5;
    # 3 s = 50/6 = 8.333; avg = (0 + 12.5 + 8.333) / 3 = 6.944.
    assert r.rate_mean_of_steps_upto_horizon_pct.as_tuple() == pytest.approx(
        (0.0, 12.5, 50 / 6, (12.5 + 50 / 6) / 3)
    )
    # Any collision up to T: 1 s = 0; 2 s and 3 s: frame 0 of 2 = 50 %.
    assert r.rate_any_upto_horizon_pct.as_tuple() == pytest.approx((0.0, 50.0, 50.0, 100 / 3))
    assert r.num_frames == 2 and r.num_gt_colliding_steps == 0


def test_steps_where_the_recorded_trajectory_collides_are_excluded_by_default():
    # Both the planned and the recorded ego overlap the car at step 2: annotation noise, as ST-P3 and
    # UniAD treat it -> not a collision, but the frame stays in the denominator.
    boxes, valid = _agents_at({1: (4.0, 0.0, CAR_LENGTH, CAR_WIDTH, 0.0)})
    pred, gt = _straight(2.0)[None], _straight(2.0, 0.5)[None]
    full = torch.ones(1, 6, dtype=torch.bool)
    excluded = CollisionMetric()
    excluded.update(pred, gt, full, boxes, valid)
    r = excluded.compute()
    assert r.rate_per_waypoint_pct[1] == 0.0 and r.num_gt_colliding_steps == 1 and r.num_frames == 1
    counted = CollisionMetric(CollisionConfig(exclude_steps_where_gt_collides=False))
    counted.update(pred, gt, full, boxes, valid)
    assert counted.compute().rate_at_horizon_pct.at_1s == 100.0


def test_heading_matters_an_axis_aligned_ego_box_would_collide():
    # Ego drives left (+y) 2 m per step: at step 2 it stands at (0, 4) heading 90 degrees and covers
    # x in [-0.925, 0.925]. A 1 m cone centred at (1.6, 4) covers x in [1.1, 2.1]: clear. An
    # unrotated box (x in [-2.042, 2.042]) would hit it.
    traj = torch.tensor([[0.0, 2.0 * (t + 1)] for t in range(6)])[None]
    boxes, valid = _agents_at({1: (1.6, 4.0, 1.0, 1.0, 0.0)})
    assert not ego_collisions(traj, boxes, valid, CollisionConfig()).any()
    # The same cone one metre closer (x in [0.1, 1.1]) is hit by the rotated box.
    boxes_close, _ = _agents_at({1: (0.6, 4.0, 1.0, 1.0, 0.0)})
    assert (
        ego_collisions(traj, boxes_close, valid, CollisionConfig())[0].tolist() == [False, True] + [False] * 4
    )


def test_invalid_agents_and_incomplete_futures_are_ignored():
    boxes, valid = _agents_at({0: (2.0, 0.0, CAR_LENGTH, CAR_WIDTH, 0.0)})
    gt = _straight(2.0, 3.5)[None]
    metric = CollisionMetric()
    metric.update(
        _straight(2.0)[None], gt, torch.ones(1, 6, dtype=torch.bool), boxes, torch.zeros_like(valid)
    )
    partial = torch.ones(1, 6, dtype=torch.bool)
    partial[0, 5] = False
    metric.update(_straight(2.0)[None], gt, partial, boxes, valid)
    r = metric.compute()
    assert r.num_frames == 1 and r.rate_at_horizon_pct.at_1s == 0.0


def test_bad_config_and_bad_boxes_are_clear_errors():
    with pytest.raises(ValueError, match="CollisionConfig.ego_width_m must be > 0"):
        CollisionConfig(ego_width_m=0.0)
    boxes, valid = _agents_at({0: (2.0, 0.0, -1.0, CAR_WIDTH, 0.0)})
    traj, full = _straight(2.0)[None], torch.ones(1, 6, dtype=torch.bool)
    with pytest.raises(ValueError, match="length or width <= 0"):
        CollisionMetric().update(traj, traj, full, boxes, valid)
    with pytest.raises(ValueError, match="agent_boxes_BTN5 must have shape"):
        CollisionMetric().update(traj, traj, full, boxes[..., :4], valid)


def test_collate_future_agents_from_the_prepared_records():
    records = pytest.importorskip("occvla.data.records", reason="the data layer's prepared-record module")
    car = records.AgentBox("inst-car", "car", (6.0, 0.0), 0.0, (CAR_LENGTH, CAR_WIDTH))
    walker = records.AgentBox("inst-ped", "pedestrian", (4.0, 0.0), 0.0, (0.7, 0.7))
    # Frame 0: the pedestrian at step 2, the car at step 3; frame 1: nothing (scene ended).
    frames = [((), (walker,), (car, walker), (), (), ()), ((),) * 6]
    boxes, valid = collate_future_agents(frames)
    assert boxes.shape == (2, 6, 2, 5) and valid.sum() == 3
    assert boxes[0, 2, 0].tolist() == [6.0, 0.0, CAR_LENGTH, CAR_WIDTH, 0.0]
    pred = torch.stack([_straight(2.0), _straight(2.0)])
    gt = pred + torch.tensor([0.0, 10.0])
    metric = CollisionMetric()
    metric.update(pred, gt, torch.ones(2, 6, dtype=torch.bool), boxes, valid)
    assert metric.compute().rate_per_waypoint_pct[:3] == pytest.approx((0.0, 50.0, 50.0))
    # UniAD's protocol drops pedestrians: only the car at step 3 remains.
    boxes, valid = collate_future_agents(frames, exclude_detection_names=("pedestrian",))
    metric = CollisionMetric()
    metric.update(pred, gt, torch.ones(2, 6, dtype=torch.bool), boxes, valid)
    assert metric.compute().rate_per_waypoint_pct[:3] == pytest.approx((0.0, 0.0, 50.0))
    with pytest.raises(ValueError, match="frame 0: future_agents has 5 steps"):
        collate_future_agents([((),) * 5])


def test_frames_without_any_agent_never_collide():
    boxes, valid = collate_future_agents([((),) * 6])
    assert boxes.shape == (1, 6, 0, 5)
    metric = CollisionMetric()
    metric.update(
        _straight(2.0)[None], _straight(2.0)[None], torch.ones(1, 6, dtype=torch.bool), boxes, valid
    )
    assert metric.compute().rate_any_upto_horizon_pct.at_3s == 0.0


def _clipped_area(subject, clip):
    """Area of convex polygon `subject` clipped by convex CCW polygon `clip` (Sutherland-Hodgman):
    an overlap test independent of separating axes."""
    out = [tuple(p) for p in subject]
    for i in range(len(clip)):
        (ax, ay), (bx, by) = clip[i], clip[(i + 1) % len(clip)]

        def inside(p, ax=ax, ay=ay, bx=bx, by=by):
            return (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) >= 0

        def cross_point(p, q, ax=ax, ay=ay, bx=bx, by=by):
            d1 = (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax)
            d2 = (bx - ax) * (q[1] - ay) - (by - ay) * (q[0] - ax)
            s = d1 / (d1 - d2)
            return (p[0] + s * (q[0] - p[0]), p[1] + s * (q[1] - p[1]))

        polygon, out = out, []
        for j in range(len(polygon)):
            p, q = polygon[j], polygon[(j + 1) % len(polygon)]
            if inside(q):
                if not inside(p):
                    out.append(cross_point(p, q))
                out.append(q)
            elif inside(p):
                out.append(cross_point(p, q))
        if not out:
            return 0.0
    return 0.5 * abs(sum(out[k][0] * out[k - 1][1] - out[k - 1][0] * out[k][1] for k in range(len(out))))


def test_separating_axes_agree_with_polygon_clipping_on_random_boxes():
    g = torch.Generator().manual_seed(0)
    n = 400
    centers = torch.rand(n, 2, 2, generator=g, dtype=torch.float64) * 8.0
    sizes = torch.rand(n, 2, 2, generator=g, dtype=torch.float64) * 4.0 + 0.3
    yaws = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 * math.pi
    corners = box_corners(centers, sizes[..., 0], sizes[..., 1], yaws)  # (n, 2, 4, 2), CCW
    sat = boxes_overlap(corners[:, 0], corners[:, 1])
    areas = [_clipped_area(corners[i, 0].tolist(), corners[i, 1].tolist()) for i in range(n)]
    clear_cut = [i for i in range(n) if areas[i] == 0.0 or areas[i] > 1e-9]  # drop grazing contacts
    assert len(clear_cut) > 0.95 * n
    assert 0.2 * n < int(sat.sum()) < 0.8 * n  # both outcomes are well represented
    assert [bool(sat[i]) for i in clear_cut] == [areas[i] > 0.0 for i in clear_cut]
