"""Collating the prepared split's future agent boxes into the collision metric's tensors.

Shape legend: B frames, T future waypoints, N agents (padded to the batch maximum), 5 =
`collision.AGENT_BOX_FIELDS` (x, y, length, width, yaw), current ego frame.

The input per frame is what the data layer stores in `FrameRecord.future_agents`: for each future
step a sequence of boxes with `center_xy`, `yaw`, `length_width` and `detection_name` (the
`records.AgentBox` dataclass); a step past the end of the scene holds no box.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from occvla.constants import FUTURE_STEPS
from occvla.metrics.collision import AGENT_BOX_FIELDS


def collate_future_agents(
    future_agents_per_frame: Sequence[Sequence[Sequence[Any]]],
    exclude_detection_names: Sequence[str] = (),
    dtype: torch.dtype = torch.float64,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(agent_boxes_BTN5, agent_valid_BTN) for `CollisionMetric.update`.

    `exclude_detection_names` drops classes from the collision check. Which agents the published
    protocols draw is chosen from the records in `occvla.eval.collision_agents`.
    """
    excluded = set(exclude_detection_names)
    kept = []
    for b, steps in enumerate(future_agents_per_frame):
        if len(steps) != FUTURE_STEPS:
            raise ValueError(f"frame {b}: future_agents has {len(steps)} steps, expected {FUTURE_STEPS}")
        kept.append([[a for a in step if a.detection_name not in excluded] for step in steps])
    num_agents = max((len(step) for steps in kept for step in steps), default=0)
    boxes = torch.zeros(len(kept), FUTURE_STEPS, num_agents, len(AGENT_BOX_FIELDS), dtype=dtype)
    valid = torch.zeros(len(kept), FUTURE_STEPS, num_agents, dtype=torch.bool)
    for b, steps in enumerate(kept):
        for t, step in enumerate(steps):
            for n, agent in enumerate(step):
                (x, y), (length, width) = agent.center_xy, agent.length_width
                boxes[b, t, n] = torch.tensor([x, y, length, width, agent.yaw], dtype=dtype)
                valid[b, t, n] = True
    return boxes, valid
