"""Which agents each `CollisionConvention` checks the ego against, chosen from the prepared records,
and the lidar positions the raster conventions need: the agent arguments of `CollisionMetric.update`.

A `FrameRecord` holds `future_agents` (for each future step the boxes of the detection-class agents
annotated at that key frame, current ego frame; none past the scene's end), `objects` (the agents
annotated now) and `lidar_top_xyz`.

What each convention draws (facts from the reference code):
  EXACT   every future box, less `exclude_detection_names`.
  UNIAD   every future box of UniAD's `vehicle_classes` (GenerateOccFlowLabels, only_vehicle=True).
          The released config sets filter_invisible=False ("vis_token is not in pkl") and the future
          boxes are never filtered by lidar points (occ_filter_by_valid_flag is False), so
          low-visibility and point-less boxes count; pedestrians do not.
  VAD     the agents annotated *now* (its `gt_bboxes_3d`) of the vehicle.* and human.pedestrian.*
          categories left by its test pipeline's class filter (so UniAD's vehicles + pedestrian),
          with lidar points (num_lidar_pts > 0: NuScenesDataset without use_valid_flag) and centre
          inside its point_cloud_range (lidar frame: under 15 m sideways, under 30 m fore and aft),
          drawn at their annotated future poses (the converter follows `ann['next']` and stops at the
          first gap) with their current size. Agents that appear later are not drawn.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from occvla.data.errors import DataFormatError
from occvla.data.records import AgentBox, FrameRecord
from occvla.metrics.agent_boxes import collate_future_agents
from occvla.metrics.collision import CollisionConvention

UNIAD_CLASSES = frozenset({"car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle"})
VAD_CLASSES = UNIAD_CLASSES | {"pedestrian"}
# VAD's point_cloud_range [-15, -30, -2, 15, 30, 2] in its lidar frame (x right, y forward).
VAD_RANGE_SIDEWAYS_M = 15.0
VAD_RANGE_FORWARD_M = 30.0


def lidar_top_xyz(record: FrameRecord) -> tuple[float, float, float]:
    if record.lidar_top_xyz is None:
        raise DataFormatError(
            f"frame {record.sample_token}: the prepared record has no field 'lidar_top_xyz' (the LIDAR_TOP "
            "position the raster collision check is centred on); re-run `occvla prepare`, or evaluate "
            "with --collision exact"
        )
    return record.lidar_top_xyz


def vad_future_agents(record: FrameRecord) -> tuple[tuple[AgentBox, ...], ...]:
    """Per future step, the boxes VAD draws (module docstring): today's agents at their future poses."""
    lidar_x, lidar_y, _ = lidar_top_xyz(record)
    drawn = {
        o.instance_token: o
        for o in record.objects
        if o.detection_name in VAD_CLASSES
        and o.num_lidar_pts > 0
        and abs(o.center_xyz[0] - lidar_x) < VAD_RANGE_FORWARD_M
        and abs(o.center_xyz[1] - lidar_y) < VAD_RANGE_SIDEWAYS_M
    }
    steps, followed = [], set(drawn)
    for step in record.future_agents:
        future = {a.instance_token: a for a in step}
        followed &= set(future)  # the annotation chain ends at the first step without the agent
        steps.append(tuple(
            AgentBox(token, future[token].detection_name, future[token].center_xy, future[token].yaw,
                     (drawn[token].size_lwh[0], drawn[token].size_lwh[1]))
            for token in sorted(followed)
        ))
    return tuple(steps)


def convention_future_agents(
    record: FrameRecord, convention: CollisionConvention, exclude_detection_names: Sequence[str] = ()
) -> tuple[tuple[AgentBox, ...], ...]:
    """Per future step, the boxes `convention` checks the ego against (module docstring)."""
    if convention.rasterised and exclude_detection_names:
        raise ValueError(
            f"exclude_detection_names applies to the exact collision convention only; {convention.value!r} "
            f"fixes its classes (got {tuple(exclude_detection_names)})"
        )
    if convention is CollisionConvention.VAD:
        return vad_future_agents(record)
    if convention is CollisionConvention.UNIAD:
        return tuple(tuple(a for a in step if a.detection_name in UNIAD_CLASSES) for step in record.future_agents)
    excluded = set(exclude_detection_names)
    return tuple(tuple(a for a in step if a.detection_name not in excluded) for step in record.future_agents)


@dataclass(frozen=True)
class CollisionInputs:
    """The agent and lidar arguments of `CollisionMetric.update` for a batch of records."""

    agent_boxes_BTN5: torch.Tensor
    agent_valid_BTN: torch.Tensor
    lidar_xy_B2: torch.Tensor | None  # None under EXACT, which does not use the lidar

    def to(self, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        lidar = None if self.lidar_xy_B2 is None else self.lidar_xy_B2.to(device)
        return self.agent_boxes_BTN5.to(device), self.agent_valid_BTN.to(device), lidar


def collision_inputs(
    records: Sequence[FrameRecord],
    convention: CollisionConvention,
    exclude_detection_names: Sequence[str] = (),
    dtype: torch.dtype = torch.float64,
) -> CollisionInputs:
    steps = [convention_future_agents(r, convention, exclude_detection_names) for r in records]
    boxes, valid = collate_future_agents(steps, dtype=dtype)
    lidar = None
    if convention.rasterised:
        lidar = torch.tensor([lidar_top_xyz(r)[:2] for r in records], dtype=dtype).reshape(len(records), 2)
    return CollisionInputs(boxes, valid, lidar)
