"""NuScenes-QA's question types, its status words and one question as a record: the vocabulary the world
that writes questions (sim/qa.py), the reader (data/nuscenes_qa.py) and the metric (metrics/qa.py) share."""

from __future__ import annotations

from dataclasses import dataclass

TEMPLATE_TYPES: tuple[str, ...] = ("exist", "count", "object", "status", "comparison")
# nuScenes attribute -> the status word of NuScenes-QA's closed answer vocabulary.
STATUS_BY_ATTRIBUTE: dict[str, str] = {
    "vehicle.moving": "moving",
    "vehicle.parked": "parked",
    "vehicle.stopped": "stopped",
    "pedestrian.moving": "moving",
    "pedestrian.standing": "standing",
    "pedestrian.sitting_lying_down": "not standing",
    "cycle.with_rider": "with rider",
    "cycle.without_rider": "without rider",
}
STATUSES: tuple[str, ...] = tuple(sorted(set(STATUS_BY_ATTRIBUTE.values())))


@dataclass(frozen=True)
class QAPair:
    sample_token: str
    question: str
    answer: str
    num_hop: int
    template_type: str
