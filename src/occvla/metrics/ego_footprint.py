"""The footprint of a box and of the tracked ego at one step: the polygons every PDM sub-score that asks
"does the car touch X" reads (kept apart so the sub-score files need not import one another)."""

from __future__ import annotations

import math

import numpy as np
from shapely import Polygon

from occvla.constants import EGO_LENGTH_M, EGO_WIDTH_M
from occvla.metrics.plan_tracking import TrackedStates


def box(x: float, y: float, yaw: float, length: float, width: float) -> Polygon:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(length / 2, width / 2), (length / 2, -width / 2), (-length / 2, -width / 2), (-length / 2, width / 2)]
    return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in corners])


def ego_box(states: TrackedStates, k: int, shift_m: float = 0.0) -> Polygon:
    """The ego at step k, moved `shift_m` along its heading (TTC's constant-velocity projection)."""
    yaw = float(states.yaw_T[k])
    x, y = states.xy_T2[k] + shift_m * np.array([math.cos(yaw), math.sin(yaw)])
    return box(float(x), float(y), yaw, EGO_LENGTH_M, EGO_WIDTH_M)
