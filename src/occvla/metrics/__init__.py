"""The paper's metrics as standalone accumulators: update(batch tensors) ... compute() -> result.

Each accumulator sums per-frame quantities and all-reduces the sums in `compute()` when
`torch.distributed` is initialised, so the result is the dataset-level value whatever the number
of processes. Results are frozen dataclasses (percent for rates/accuracies/IoUs, metres for L2).
"""

from occvla.metrics.agent_boxes import collate_future_agents
from occvla.metrics.collision import (
    AGENT_BOX_FIELDS,
    CollisionConfig,
    CollisionConvention,
    CollisionMetric,
    CollisionResult,
)
from occvla.metrics.horizons import HORIZON_NAMES, HORIZON_WAYPOINTS, HorizonValues
from occvla.metrics.meta_action import MetaActionAccuracyMetric, MetaActionResult
from occvla.metrics.occupancy import OccupancyMetric, OccupancyResult, upsample_to_grid
from occvla.metrics.planning import (
    CONVENTION_FRAME_SETS,
    PlanningFrameSet,
    PlanningL2Metric,
    PlanningL2Result,
    l2_at_horizon,
    l2_mean_upto_horizon,
    l2_per_waypoint,
)
from occvla.metrics.qa import QA_HOPS, QA_TEMPLATE_TYPES, QAAccuracyMetric, QAResult, normalize_answer
from occvla.metrics.scalars import to_scalars

__all__ = [
    "CONVENTION_FRAME_SETS",
    "AGENT_BOX_FIELDS",
    "HORIZON_NAMES",
    "HORIZON_WAYPOINTS",
    "QA_HOPS",
    "QA_TEMPLATE_TYPES",
    "CollisionConfig",
    "CollisionConvention",
    "CollisionMetric",
    "CollisionResult",
    "HorizonValues",
    "MetaActionAccuracyMetric",
    "MetaActionResult",
    "OccupancyMetric",
    "OccupancyResult",
    "PlanningFrameSet",
    "PlanningL2Metric",
    "PlanningL2Result",
    "QAAccuracyMetric",
    "QAResult",
    "l2_at_horizon",
    "l2_mean_upto_horizon",
    "l2_per_waypoint",
    "collate_future_agents",
    "normalize_answer",
    "to_scalars",
    "upsample_to_grid",
]
