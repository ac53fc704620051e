"""What the model returns: typed losses and predictions."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from occvla.core.meta_action import MetaAction


@dataclass
class LossOutput:
    """`total` is what backward() runs on; `terms` holds each weighted-or-not component, detached
    or not as the model decides, keyed by a stable name used in logs ("text", "occ", "plan", ...)."""

    total: torch.Tensor
    terms: dict[str, torch.Tensor] = field(default_factory=dict)


@dataclass
class Prediction:
    """One batch of predictions. Shape legend: B batch, T=6 future waypoints, X/Y/Z model grid."""

    texts: list[str]  # generated chain of thought, one per row
    meta_actions: list[MetaAction]  # parsed from `texts` (fallback where unparsable)
    meta_action_parsed: list[bool]  # False where `texts` held no readable meta action
    waypoints_BT2: torch.Tensor  # float32 (B, 6, 2), ego frame, metres
    occupancy_BXYZ: torch.Tensor | None = None  # int64 class ids, only when asked for
