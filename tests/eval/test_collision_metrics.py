"""Collision rate: exact oriented-box overlap, headings from the trajectory, the horizon conventions, and
the field's 0.5 m BEV raster check as UniAD and VAD draw it (against hand-made cases and a re-derivation)."""

import math

import pytest
import torch

from occvla.metrics import CollisionConfig, CollisionMetric, collate_future_agents
from occvla.metrics.boxes import box_corners, boxes_overlap, headings_from_trajectory
from occvla.metrics.collision import CollisionConvention, _check_lidar, ego_collisions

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
    with pytest.raises(ValueError, match="CollisionConfig.ego_width_m must be a positive number, got 0.0"):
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


# --- the field's raster conventions (UniAD, VAD) ----------------------------------------------------

LIDAR_TOP_XYZ = (0.94, 0.0, 1.84)  # nuScenes' LIDAR_TOP calibrated_sensor translation (ego frame)


def _object(token, name, xy, size_lw, num_lidar_pts=10, visibility=4):
    from occvla.data.nuscenes_source import ObjectBox

    return ObjectBox(token, f"category.{name}", name, (), (xy[0], xy[1], 0.8), (*size_lw, 1.5), 0.0,
                     (0.0, 0.0), num_lidar_pts, visibility)


def _record(objects, lidar=LIDAR_TOP_XYZ, future=None):
    """What the collision inputs read of a `FrameRecord`; the agents stand still over the 6 steps."""
    from types import SimpleNamespace

    from occvla.data.records import AgentBox

    if future is None:
        future = tuple(
            tuple(AgentBox(o.instance_token, o.detection_name, o.center_xyz[:2], o.yaw, o.size_lwh[:2]) for o in objects)
            for _ in range(6)
        )
    return SimpleNamespace(sample_token="tok", objects=tuple(objects), future_agents=future, lidar_top_xyz=lidar)


def _rates(convention, record, pred_T2=None, gt_T2=None):
    """Per-waypoint collision rate (%) of one frame: planned straight at 2 m a step unless given."""
    from occvla.eval.collision_agents import collision_inputs
    from occvla.metrics import CollisionConvention

    pred = (_straight(2.0) if pred_T2 is None else pred_T2)[None]
    gt = (_straight(2.0, 10.0) if gt_T2 is None else gt_T2)[None]  # a lane far left: never collides
    metric = CollisionMetric(CollisionConfig(CollisionConvention(convention)))
    metric.update(pred, gt, torch.ones(1, 6, dtype=torch.bool), *collision_inputs([record], metric.config.convention).to("cpu"))
    result = metric.compute()
    assert result.convention == convention
    return result.rate_per_waypoint_pct


def test_raster_ego_footprint_is_the_reference_32_cells():
    from occvla.metrics.bev_raster import ego_footprint_offsets

    # skimage polygon of (+-2.042 + 0.5, +-0.925) m on the grid whose cell 0 is centred at -49.75 m.
    assert ego_footprint_offsets(4.084, 1.85) == (list(range(97, 105)), list(range(98, 102)))


def test_a_pedestrian_hit_counts_for_vad_and_exact_but_not_for_uniad():
    # A pedestrian stands at x = 8 m on the planned path; the ego box reaches it at step 3 (x = 6).
    record = _record([_object("ped", "pedestrian", (8.0, 0.0), (0.7, 0.7))])
    assert _rates("vad", record)[:4] == (0.0, 0.0, 100.0, 100.0)
    assert _rates("exact", record)[:4] == (0.0, 0.0, 100.0, 100.0)
    assert _rates("uniad", record) == (0.0,) * 6  # UniAD's occupancy labels are vehicles only


def test_visibility_never_filters_and_only_vad_needs_lidar_points():
    # A car parked on the path, seen 0-40 % (visibility token 1). UniAD's released config has
    # filter_invisible=False and VAD filters none either; VAD drops boxes without lidar points.
    seen = _record([_object("car", "car", (10.0, 0.0), (4.0, 1.8), num_lidar_pts=3, visibility=1)])
    pointless = _record([_object("car", "car", (10.0, 0.0), (4.0, 1.8), num_lidar_pts=0, visibility=1)])
    assert _rates("uniad", seen)[2] == 100.0 and _rates("vad", seen)[2] == 100.0
    assert _rates("uniad", pointless)[2] == 100.0 and _rates("vad", pointless) == (0.0,) * 6


def test_vad_draws_only_agents_present_now_within_its_range():
    from occvla.data.records import AgentBox

    car = AgentBox("late", "car", (10.0, 0.0), 0.0, (4.0, 1.8))
    # A car that is annotated only from step 2 on (it was not there now): UniAD draws it, VAD cannot.
    late = _record([], future=((), (car,), (car,), (car,), (car,), (car,)))
    assert _rates("uniad", late)[2] == 100.0 and _rates("vad", late) == (0.0,) * 6
    # Now 31 m ahead of the lidar (outside VAD's +-30 m), then on the path: VAD never draws it.
    far_now = _record([_object("far", "car", (32.0, 0.0), (4.0, 1.8))],
                      future=tuple((AgentBox("far", "car", (10.0, 0.0), 0.0, (4.0, 1.8)),) for _ in range(6)))
    assert _rates("uniad", far_now)[2] == 100.0 and _rates("vad", far_now) == (0.0,) * 6


def test_the_raster_catches_a_car_that_exact_boxes_miss_and_vice_versa():
    # The raster's ego columns 98..101 stand for right = -1.0 .. +0.5 m (cell centres): the
    # footprint sits a quarter cell to the left of the true box (y in [-0.925, 0.925]).
    # Left: a car whose near edge is 1.2 m left (0.275 m clear of the box) fills column 98.
    left = _record([_object("l", "car", (6.0, 1.2 + 0.9), (4.0, 1.8))])
    assert _rates("exact", left) == (0.0,) * 6
    assert _rates("uniad", left)[2] == 100.0 and _rates("vad", left)[2] == 100.0
    # Right: a car overlapping the box by 0.075 m (near edge 0.85 m right) starts at column 102.
    right = _record([_object("r", "car", (6.0, -0.85 - 0.9), (4.0, 1.8))])
    assert _rates("exact", right)[2] == 100.0
    assert _rates("uniad", right) == (0.0,) * 6 and _rates("vad", right) == (0.0,) * 6


def test_the_lidar_offset_turns_a_near_miss_into_a_hit():
    # A car whose rear is 3.0 m ahead of the rear axle at step 3 (x = 6). The raster box's front is
    # 0.5 + 2.042 m ahead of the lidar: 3.48 m ahead of the axle with nuScenes' lidar (0.94 m
    # forward) -> hit; 2.54 m with a lidar on the axle -> miss; the exact box's front is at 2.04 m.
    car_at_step_3 = _record([_object("c", "car", (6.0 + 3.0 + 2.0, 0.0), (4.0, 1.8))])
    assert _rates("uniad", car_at_step_3)[2] == 100.0
    assert _rates("uniad", _record(car_at_step_3.objects, lidar=(0.0, 0.0, 1.84)))[2] == 0.0
    assert _rates("exact", car_at_step_3)[2] == 0.0


def test_raster_conventions_need_the_lidar_and_refuse_exact_only_options():
    from occvla.data.errors import DataFormatError
    from occvla.eval.collision_agents import collision_inputs
    from occvla.eval.evaluate import EvalConfig
    from occvla.metrics import CollisionConvention

    old_split = _record([_object("c", "car", (8.0, 0.0), (4.0, 1.8))], lidar=None)
    with pytest.raises(DataFormatError, match="no field 'lidar_top_xyz'.*--collision exact"):
        collision_inputs([old_split], CollisionConvention.UNIAD)
    assert _rates("exact", old_split)[2] == 100.0  # the exact check never needed it
    traj, full = _straight(2.0)[None], torch.ones(1, 6, dtype=torch.bool)
    boxes, valid = _agents_at({})
    with pytest.raises(ValueError, match="'vad' collision convention needs lidar_xy_B2"):
        CollisionMetric(CollisionConfig(CollisionConvention.VAD)).update(traj, traj, full, boxes, valid)
    with pytest.raises(ValueError, match="ego_center_offset_m applies to the exact convention only"):
        CollisionConfig(CollisionConvention.UNIAD, ego_center_offset_m=0.5)
    with pytest.raises(ValueError, match="CollisionConfig.convention must be a CollisionConvention"):
        CollisionConfig("uniad ")
    with pytest.raises(ValueError, match="collision_exclude applies to the exact collision convention only"):
        EvalConfig(collision_convention=CollisionConvention.UNIAD, collision_exclude=("pedestrian",))


def _reference_raster_collides(lidar_fr, corners_fr, rows_from_front, length=4.084, width=1.85):
    """The raster rule re-derived on a full 200 x 200 grid, one cell at a time: the ego footprint is
    the cells whose centres lie in [-L/2 + 0.5, L/2 + 0.5) x [-W/2, W/2) m, moved by the lidar's
    offset in cells and floored; agents are filled by cv2 itself from their rounded corners."""
    cv2 = pytest.importorskip("cv2")
    import numpy as np

    occupied = np.zeros((200, 200), dtype=np.uint8)
    for corners in corners_fr:
        fwd, right = corners[:, 0], corners[:, 1]
        rows = np.round(((-fwd if rows_from_front else fwd) + 50.0) / 0.5)
        cv2.fillPoly(occupied, [np.stack([np.round((right + 50.0) / 0.5), rows], 1).astype(np.int32)], 1)
    f, r = lidar_fr
    for i in range(200):
        for j in range(200):
            centre_f, centre_r = -49.75 + 0.5 * i, -49.75 + 0.5 * j
            if -length / 2 + 0.5 <= centre_f < length / 2 + 0.5 and -width / 2 <= centre_r < width / 2:
                row = math.floor(200 - (i + f / 0.5)) if rows_from_front else math.floor(i + f / 0.5)
                col = math.floor(j + r / 0.5)
                if occupied[min(max(row, 0), 199), min(max(col, 0), 199)]:
                    return True
    return False


@pytest.mark.parametrize("convention", ["uniad", "vad"])
def test_raster_check_matches_a_cell_by_cell_rederivation_on_random_scenes(convention):
    from occvla.metrics import CollisionConvention

    g = torch.Generator().manual_seed(3)
    B, N = 8, 2
    lidar_B2 = torch.tensor([0.94, 0.0]) + torch.randn(B, 2, generator=g, dtype=torch.float64) * 0.3
    steps = torch.stack([torch.full((B, 6), 2.0), torch.randn(B, 6, generator=g) * 0.6], dim=-1).double()
    traj_BT2 = torch.cumsum(steps, dim=1)  # 2 m forward a step, swerving
    boxes = torch.cat([
        traj_BT2[:, :, None, :] + torch.randn(B, 6, N, 2, generator=g, dtype=torch.float64) * 3.0,
        torch.rand(B, 6, N, 2, generator=g, dtype=torch.float64) * 4.0 + 0.4,
        torch.rand(B, 6, N, 1, generator=g, dtype=torch.float64) * 2 * math.pi,
    ], dim=-1)
    valid = torch.ones(B, 6, N, dtype=torch.bool)
    config = CollisionConfig(CollisionConvention(convention))
    got = ego_collisions(traj_BT2, boxes, valid, config, lidar_B2)
    corners = box_corners(boxes[..., :2], boxes[..., 2], boxes[..., 3], boxes[..., 4])  # (B, 6, N, 4, 2)
    expected = torch.zeros(B, 6, dtype=torch.bool)
    for b in range(B):
        lx, ly = lidar_B2[b].tolist()
        for t in range(6):
            step = traj_BT2[b, t] - (traj_BT2[b, t - 1] if t else torch.zeros(2, dtype=torch.float64))
            yaw = math.atan2(step[1], step[0])
            x, y = traj_BT2[b, t].tolist()
            lidar_fr = (x + math.cos(yaw) * lx - math.sin(yaw) * ly - lx, -(y + math.sin(yaw) * lx + math.cos(yaw) * ly - ly))
            agents = [torch.stack([c[:, 0] - lx, -(c[:, 1] - ly)], 1).numpy() for c in corners[b, t]]
            expected[b, t] = _reference_raster_collides(lidar_fr, agents, convention == "vad")
    assert 0 < int(expected.sum()) < expected.numel()  # both outcomes occur
    assert got.tolist() == expected.tolist()


def test_polygon_fill_is_cv2_fillpoly_on_random_boxes():
    cv2 = pytest.importorskip("cv2")
    import numpy as np

    from occvla.metrics.bev_raster import cells_in_polygons

    rng = np.random.default_rng(0)
    side = 48
    rows, cols = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    for _ in range(300):
        length, width, yaw = rng.uniform(0.6, 24.0), rng.uniform(0.5, 5.0), rng.uniform(-math.pi, math.pi)
        corners = box_corners(torch.tensor(rng.uniform(14, 34, 2)), torch.tensor(length), torch.tensor(width),
                              torch.tensor(yaw))
        vertices = torch.round(corners).long()
        image = np.zeros((side, side), dtype=np.uint8)
        cv2.fillPoly(image, [vertices.numpy().astype(np.int32)], 1)
        mine = cells_in_polygons(cols.reshape(1, 1, -1), rows.reshape(1, 1, -1),
                                 vertices[:, 0].reshape(1, 1, 1, 4), vertices[:, 1].reshape(1, 1, 1, 4))
        assert np.array_equal(mine.reshape(side, side).numpy(), image.astype(bool)), vertices.tolist()


def test_no_scored_frame_gives_no_rate_and_rasterised_conventions_refuse_any_ego_offset():
    result = CollisionMetric(sync=False).compute()
    assert result.num_frames == 0 and result.rate_at_horizon_pct is None  # not 0/0
    for offset in (0.5, -0.5):  # UniAD / VAD fix the ego box's place: any offset, either way, is refused
        with pytest.raises(ValueError, match="ego_center_offset_m"):
            CollisionConfig(convention=CollisionConvention.UNIAD, ego_center_offset_m=offset)


def test_a_lidar_position_of_the_wrong_shape_is_refused_even_when_finite():
    for bad in (torch.zeros(2, 3), torch.zeros(3, 2)):
        with pytest.raises(ValueError, match=r"lidar_xy_B2 must be finite of shape \(2, 2\)"):
            _check_lidar(bad, 2, CollisionConvention.UNIAD)
    with pytest.raises(ValueError, match="lidar_xy_B2 must be finite"):
        _check_lidar(torch.tensor([[0.0, float("nan")], [0.0, 0.0]]), 2, CollisionConvention.UNIAD)
