"""Flat, stable scalar names for logging a result (TensorBoard, JSONL): `to_scalars(result)`.

Names spell the convention out (`l2_mean_upto_3s_m` vs `l2_at_3s_m`); values that are undefined
(None: no frame, no question of a group, a class absent from ground truth and prediction) are left
out rather than logged as 0.
"""

from __future__ import annotations

from functools import singledispatch

from occvla.constants import OCC_CLASS_NAMES, OCC_MIOU_CLASSES
from occvla.metrics.accumulator import PERCENT
from occvla.metrics.collision import CollisionResult
from occvla.metrics.horizons import HORIZON_NAMES, HorizonValues
from occvla.metrics.meta_action import MetaActionResult
from occvla.metrics.occupancy import OccupancyResult
from occvla.metrics.planning import PlanningL2Result
from occvla.metrics.qa import QA_TEMPLATE_TYPES, QAResult

_HORIZON_KEYS = (*HORIZON_NAMES, "avg")


def _horizons(prefix: str, values: HorizonValues | None, unit: str) -> dict[str, float]:
    if values is None:
        return {}
    return {f"{prefix}_{h}_{unit}": v for h, v in zip(_HORIZON_KEYS, values.as_tuple(), strict=True)}


def _present(pairs: dict[str, float | None]) -> dict[str, float]:
    return {k: float(v) for k, v in pairs.items() if v is not None}


@singledispatch
def to_scalars(result) -> dict[str, float]:
    raise ValueError(f"to_scalars: no scalar names for {type(result).__name__}")


@to_scalars.register
def _(result: PlanningL2Result) -> dict[str, float]:
    return {
        **_horizons("l2_mean_upto", result.l2_mean_upto_horizon_m, "m"),
        **_horizons("l2_at", result.l2_at_horizon_m, "m"),
    }


@to_scalars.register
def _(result: CollisionResult) -> dict[str, float]:
    return {
        **_horizons("collision_mean_upto", result.rate_mean_of_steps_upto_horizon_pct, "pct"),
        **_horizons("collision_at", result.rate_at_horizon_pct, "pct"),
        **_horizons("collision_any_upto", result.rate_any_upto_horizon_pct, "pct"),
    }


@to_scalars.register
def _(result: OccupancyResult) -> dict[str, float]:
    per_class = {f"occ_iou_{OCC_CLASS_NAMES[c]}_pct": result.iou_pct_by_class[c] for c in OCC_MIOU_CLASSES}
    return _present(
        {"occ_miou_pct": result.miou_pct, "occ_geometric_iou_pct": result.geometric_iou_pct, **per_class}
    )


@to_scalars.register
def _(result: QAResult) -> dict[str, float]:
    pairs: dict[str, float | None] = {"qa_acc_pct": result.accuracy_pct}
    for t in QA_TEMPLATE_TYPES:
        group = result.by_type[t]
        pairs |= {
            f"qa_{t}_h0_pct": group.h0_pct,
            f"qa_{t}_h1_pct": group.h1_pct,
            f"qa_{t}_all_pct": group.all_pct,
        }
    return _present(pairs)


@to_scalars.register
def _(result: MetaActionResult) -> dict[str, float]:
    unparsed = None if result.num_frames == 0 else result.num_unparsed / result.num_frames * PERCENT
    return _present(
        {
            "meta_velocity_acc_pct": result.velocity_accuracy_pct,
            "meta_direction_acc_pct": result.direction_accuracy_pct,
            "meta_average_acc_pct": result.average_pct,
            "meta_overall_acc_pct": result.overall_pct,
            "meta_unparsed_pct": unparsed,
        }
    )
