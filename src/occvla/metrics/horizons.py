"""The planning horizons "1s / 2s / 3s" and the value of a metric at each of them.

Horizons are 1-based future waypoints (`constants.PLANNING_HORIZON_WAYPOINTS`: 2, 4, 6 at 2 Hz);
"avg" is the mean of the three reported values (the paper's and the field's "Avg." column).
"""

from __future__ import annotations

from dataclasses import dataclass

from occvla.constants import PLANNING_HORIZON_WAYPOINTS

HORIZON_NAMES: tuple[str, ...] = tuple(PLANNING_HORIZON_WAYPOINTS)  # ("1s", "2s", "3s")
HORIZON_WAYPOINTS: tuple[int, ...] = tuple(PLANNING_HORIZON_WAYPOINTS.values())  # (2, 4, 6)


@dataclass(frozen=True)
class HorizonValues:
    """A metric at 1 s, 2 s, 3 s and their mean ("avg")."""

    at_1s: float
    at_2s: float
    at_3s: float
    avg: float

    @classmethod
    def from_three(cls, values: tuple[float, float, float]) -> HorizonValues:
        if len(values) != len(HORIZON_NAMES):
            raise ValueError(f"expected {len(HORIZON_NAMES)} horizon values, got {len(values)}")
        v1, v2, v3 = (float(v) for v in values)
        return cls(at_1s=v1, at_2s=v2, at_3s=v3, avg=(v1 + v2 + v3) / len(HORIZON_NAMES))

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.at_1s, self.at_2s, self.at_3s, self.avg)
