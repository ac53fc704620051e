"""Exact Markdown output of the paper-shaped tables, fed by the real metric accumulators."""

from dataclasses import replace

import pytest
import torch

from occvla.core.meta_action import DirectionAction as D
from occvla.core.meta_action import VelocityAction as V
from occvla.eval.report_tables import (
    PLANNING_LEGEND,
    PlanningEntry,
    ReportRow,
    format_values,
    meta_action_confusion_table,
    meta_action_table,
    occupancy_table,
    planning_table,
    qa_table,
)
from occvla.metrics import (
    CollisionConvention,
    CollisionMetric,
    MetaActionAccuracyMetric,
    OccupancyMetric,
    PlanningL2Metric,
    QAAccuracyMetric,
)

GT_T2 = torch.tensor([[2.0 * (t + 1), 3.5] for t in range(6)])
# Per-waypoint errors 0.1, 0.5, 0.2, 1.0, 0.4, 3.0 (3-4-5 triangles), as in test_planning_metrics.
OFFSETS_T2 = torch.tensor([[0.06, 0.08], [0.3, 0.4], [0.12, 0.16], [0.6, 0.8], [0.24, 0.32], [1.8, 2.4]])


def _planning_entry(with_collision: bool) -> PlanningEntry:
    pred, gt, valid = (GT_T2 + OFFSETS_T2)[None], GT_T2[None], torch.ones(1, 6, dtype=torch.bool)
    l2 = PlanningL2Metric()
    l2.update(pred, gt, valid)
    if not with_collision:
        return PlanningEntry(l2.compute())
    # A car meets the planned box at step 3 (x = 6, y = 3.5 + 0.12 offset) only.
    boxes = torch.tensor([[1000.0, 1000.0, 4.0, 1.8, 0.0]] * 6)
    boxes[2] = torch.tensor([6.0, 3.6, 4.0, 1.8, 0.0])
    collision = CollisionMetric()
    collision.update(
        pred,
        gt + torch.tensor([0.0, 5.0]),
        valid,
        boxes[None, :, None],
        torch.ones(1, 6, 1, dtype=torch.bool),
    )
    return PlanningEntry(l2.compute(), collision.compute())


def test_format_values_single_spread_and_missing():
    assert format_values([0.284], 2) == "0.28"
    assert format_values([1.0, 2.0, 3.0], 2) == "2.00 ± 1.00"
    assert format_values([None, 2.0], 1) == "2.0"
    assert format_values([None], 1) == "-"


def test_planning_table_table_1_shape_both_conventions():
    table = planning_table([ReportRow("OccVLA", (_planning_entry(True),))])
    assert table == (
        "| Method | Convention | L2 1s (m) | L2 2s (m) | L2 3s (m) | L2 Avg. (m) "
        "| Col. 1s (%) | Col. 2s (%) | Col. 3s (%) | Col. Avg. (%) |\n"
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n"
        # ST-P3: L2 0.3 / 0.45 / 0.8667, avg 0.5389; collision c = [0,0,1,0,0,0] -> 0 / 25 / 16.67, avg 13.89
        "| OccVLA | ST-P3: mean over waypoints up to T | 0.30 | 0.45 | 0.87 | 0.54 | 0.00 | 25.00 | 16.67 | 13.89 |\n"
        "| OccVLA | UniAD: at waypoint T | 0.50 | 1.00 | 3.00 | 1.50 | 0.00 | 0.00 | 0.00 | 0.00 |\n"
        "| OccVLA | any collision up to T | - | - | - | - | 0.00 | 100.00 | 100.00 | 66.67 |\n"
        "\n" + PLANNING_LEGEND + "\n"
        "Frames scored: 'ST-P3: mean over waypoints up to T' 1 frames, the frames with all 6 future waypoints "
        "(VAD's fut_valid_flag); 'UniAD: at waypoint T' 1 frames, every evaluated key frame (UniAD's "
        "PlanningMetric: a missing waypoint adds 0 to the L2 and collision sums and the frame stays in the "
        "denominator); 'any collision up to T' 1 frames, the frames with all 6 future waypoints (VAD's "
        "fut_valid_flag).\n"
        "Collision check, exact: the oriented ego box on each waypoint (rear axle), exact overlap with every "
        "annotated agent's box at that time.\n"
    )


def test_planning_table_names_each_collision_convention_in_its_caption():
    exact = _planning_entry(True)
    vad = PlanningEntry(exact.l2, replace(exact.collision, convention=CollisionConvention.VAD))
    table = planning_table([ReportRow("A", (exact,)), ReportRow("B", (vad,))])
    captions = [line for line in table.splitlines() if line.startswith("Collision check")]
    assert captions == [f"Collision check, {c.caption}." for c in (CollisionConvention.EXACT, CollisionConvention.VAD)]
    assert "Collision check" not in planning_table([ReportRow("A", (_planning_entry(False),))])


def test_planning_table_ablation_with_settings_and_seed_spread():
    entry = _planning_entry(False)
    table = planning_table(
        [
            ReportRow("OccVLA", (entry,), settings=(("Ego trajectory", "✗"),)),
            ReportRow("OccVLA", (entry, entry), settings=(("Ego trajectory", "✓"),)),
        ]
    )
    lines = table.splitlines()
    assert lines[0].startswith("| Method | Ego trajectory | Convention | L2 1s (m) |")
    assert lines[1].startswith("| --- | --- | --- | ---: |")
    assert (
        lines[2]
        == "| OccVLA | ✗ | ST-P3: mean over waypoints up to T | 0.30 | 0.45 | 0.87 | 0.54 | - | - | - | - |"
    )
    assert lines[5] == (
        "| OccVLA | ✓ | UniAD: at waypoint T | 0.50 ± 0.00 | 1.00 ± 0.00 | 3.00 ± 0.00 | 1.50 ± 0.00 | - | - | - | - |"
    )
    assert len(lines) == 2 + 4 + 3  # header, 2 conventions x 2 rows (no collision row), blank, legend, frames
    assert lines[-1].startswith("Frames scored: 'ST-P3: mean over waypoints up to T' 1 frames,")
    with pytest.raises(ValueError, match="setting columns"):
        planning_table([ReportRow("a", (entry,), (("x", "1"),)), ReportRow("b", (entry,))])
    with pytest.raises(ValueError, match="at least one result"):
        ReportRow("a", ())


def test_frames_caption_per_row_when_counts_differ_and_for_an_evaluation_before_uniads_frame_set():
    entry = _planning_entry(False)
    partial = PlanningL2Metric()
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[1, 3:] = False
    partial.update(torch.stack([GT_T2 + OFFSETS_T2] * 2), torch.stack([GT_T2] * 2), valid)
    older = PlanningEntry(replace(entry.l2, l2_per_waypoint_uniad_m=None, num_frames_uniad=None))
    table = planning_table([ReportRow("A", (PlanningEntry(partial.compute()),), (("set", "x"),)),
                            ReportRow("B", (entry, older), (("set", "y"),))])
    captions = [line for line in table.splitlines() if line.startswith("Frames scored")]
    assert captions[0].startswith("Frames scored, A x: 'ST-P3: mean over waypoints up to T' 1 frames, the frames "
                                  "with all 6 future waypoints (VAD's fut_valid_flag); 'UniAD: at waypoint T' 2 frames, "
                                  "every evaluated key frame")
    # The older evaluation's UniAD values were over the full-future frames: the caption says so.
    assert captions[1] == ("Frames scored, B y: 'ST-P3: mean over waypoints up to T' 1 frames, the frames with all 6 "
                           "future waypoints (VAD's fut_valid_flag); 'UniAD: at waypoint T' 1 frames, the frames with "
                           "all 6 future waypoints (VAD's fut_valid_flag) (an evaluation written before UniAD's frame "
                           "set was scored).")


def test_qa_table_table_3_shape():
    metric = QAAccuracyMetric()
    metric.update(
        ["yes", "no", "2", "car", "moving", "yes"],
        ["yes", "yes", "2", "car", "parked", "yes"],
        ["exist", "exist", "count", "object", "status", "comparison"],
        [0, 1, 1, 0, 0, 1],
    )
    table = qa_table([ReportRow("Ours", (metric.compute(),), (("Size", "tiny"),))])
    header = "| Model | Size | " + " | ".join(
        f"{t} {p} (%)"
        for t in ("exist", "count", "object", "status", "comparison")
        for p in ("h0", "h1", "all")
    )
    assert table == (
        header + " | acc (%) |\n"
        "| --- | --- |" + " ---: |" * 16 + "\n"
        # exist 100/0/50, count -/100/100, object 100/-/100, status 0/-/0, comparison -/100/100, 4 of 6
        "| Ours | tiny | 100.0 | 0.0 | 50.0 | - | 100.0 | 100.0 | 100.0 | - | 100.0 "
        "| 0.0 | - | 0.0 | - | 100.0 | 100.0 | 66.7 |\n"
    )


def test_meta_action_table_table_4_shape_and_confusion():
    metric = MetaActionAccuracyMetric()
    # gt (accelerate, straight) x 2, (decelerate, turn left) x 2; predictions: both right, speed
    # right only, direction right only, both right -> speed 75, trajectory 75, avg 75, overall 50.
    metric.update(
        torch.tensor([V.ACCELERATE, V.ACCELERATE, V.MAINTAIN_SPEED, V.DECELERATE]),
        torch.tensor([D.GO_STRAIGHT, D.TURN_RIGHT, D.TURN_LEFT, D.TURN_LEFT]),
        torch.tensor([V.ACCELERATE, V.ACCELERATE, V.DECELERATE, V.DECELERATE]),
        torch.tensor([D.GO_STRAIGHT, D.GO_STRAIGHT, D.TURN_LEFT, D.TURN_LEFT]),
    )
    r = metric.compute()
    table = meta_action_table([ReportRow("OccVLA", (r,), (("Occupancy", "✓"),))])
    assert table == (
        "| Method | Occupancy | speed (%) | trajectory (%) | Avg. (%) | Overall (%) |\n"
        "| --- | --- | ---: | ---: | ---: | ---: |\n"
        "| OccVLA | ✓ | 75.00 | 75.00 | 75.00 | 50.00 |\n"
    )
    confusion = meta_action_confusion_table(r).splitlines()
    assert confusion[0] == "| velocity: truth \\ predicted | maintain speed | accelerate | decelerate |"
    assert confusion[2:5] == [
        "| maintain speed | 0 | 0 | 0 |",
        "| accelerate | 0 | 2 | 0 |",
        "| decelerate | 1 | 0 | 1 |",
    ]
    assert confusion[6].startswith("| direction: truth \\ predicted | go straight | turn left | turn right |")
    assert confusion[8] == "| go straight | 1 | 0 | 1 | 0 | 0 | 0 |"


def test_occupancy_table_per_class_and_skipped_classes():
    metric = OccupancyMetric()
    # car 2/4 = 50, driveable 2/3 = 66.67, everything else absent (printed "-", not 100).
    gt = torch.tensor([[4, 4, 4, 11, 11, 17, 17]])
    pred = torch.tensor([[4, 4, 11, 11, 11, 17, 4]])
    metric.update(pred, gt, torch.ones_like(gt, dtype=torch.bool))
    table = occupancy_table([ReportRow("OccVLA", (metric.compute(),))])
    lines = table.splitlines()
    assert lines[0] == (
        "| Method | mIoU (%) | IoU geo (%) | others | barrier | bicycle | bus | car | construction_vehicle "
        "| motorcycle | pedestrian | traffic_cone | trailer | truck | driveable_surface | other_flat | sidewalk "
        "| terrain | manmade | vegetation |"
    )
    assert (
        lines[2]
        == "| OccVLA | 58.33 | 83.33 | - | - | - | - | 50.00 | - | - | - | - | - | - | 66.67 | - | - | - | - | - |"
    )
