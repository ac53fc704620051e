"""Kinematic planning baselines for the demo and ablation reports, scored by the same metric on the
same frames as the model: a planner that has learned nothing useful should not look good next to them.

* constant velocity: keep the current velocity (ego frame) for 3 s, waypoint t = velocity x t;
* stand still: every waypoint at the origin (the current position).

Shape legend: B frames, T future waypoints (6 at 0.5 s), 2 = (x forward, y left) metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.data.dataset import DrivingDataset, collate_driving
from occvla.metrics.planning import PlanningFrameSet, PlanningL2Metric, PlanningL2Result

# Frames per collated batch while scoring (the demo's val split is a few frames; no model runs).
_BATCH_FRAMES = 16


def constant_velocity_BT2(velocity_B2: torch.Tensor) -> torch.Tensor:
    times_1T1 = KEYFRAME_DT_S * torch.arange(1, FUTURE_STEPS + 1, dtype=velocity_B2.dtype).view(1, -1, 1)
    return velocity_B2[:, None, :] * times_1T1


def stand_still_BT2(velocity_B2: torch.Tensor) -> torch.Tensor:
    return torch.zeros(velocity_B2.shape[0], FUTURE_STEPS, 2, dtype=velocity_B2.dtype)


BASELINES = (("constant velocity", constant_velocity_BT2), ("stand still", stand_still_BT2))


@dataclass(frozen=True)
class BaselineL2:
    name: str
    result: PlanningL2Result


def planning_baselines(dataset: DrivingDataset, max_frames: int = 0) -> list[BaselineL2]:
    """Planning L2 of each baseline over the dataset's first `max_frames` items (0: all), which must
    be the driving (CoT) items the evaluation predicts (`DatasetConfig.cot_on_every_frame`); the
    metric then scores the same frame sets as the model's (every frame for UniAD, full futures for ST-P3)."""
    frames = list(range(len(dataset)))[: max_frames or None]
    metrics = {name: PlanningL2Metric(sync=False) for name, _ in BASELINES}
    for start in range(0, len(frames), _BATCH_FRAMES):
        batch = collate_driving([dataset[i] for i in frames[start : start + _BATCH_FRAMES]], dataset.pad_token_id)
        for name, plan in BASELINES:
            metrics[name].update(plan(batch.observation.velocity_B2), batch.targets.ego_future_BT2,
                                 batch.targets.future_valid_BT)
    return [BaselineL2(name, metrics[name].compute()) for name, _ in BASELINES]


def render_baselines_table(model_name: str, model_l2: PlanningL2Result, baselines: list[BaselineL2]) -> str:
    """Markdown: L2 of the model beside the baselines, UniAD's at-T values over every frame and ST-P3's
    average over the full-future frames, each with its frame count."""
    lines = ["| planner | L2 1s (m) | L2 2s (m) | L2 3s (m) | L2 Avg. (m) | frames (UniAD) | ST-P3 Avg. (m) "
             "| frames (ST-P3) |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, result in ((model_name, model_l2), *((b.name, b.result) for b in baselines)):
        at = _cells(None if result.l2_at_horizon_m is None else result.l2_at_horizon_m.as_tuple(), 4)
        upto = _cells(None if result.l2_mean_upto_horizon_m is None else (result.l2_mean_upto_horizon_m.avg,), 1)
        lines.append(f"| {name} | {at} | {result.frames_in(PlanningFrameSet.EVERY_FRAME)} | {upto} "
                     f"| {result.frames_in(PlanningFrameSet.FULL_FUTURE)} |")
    return "\n".join(lines)


def _cells(values: tuple[float, ...] | None, count: int) -> str:
    return " | ".join(["-"] * count if values is None else (f"{v:.2f}" for v in values))
