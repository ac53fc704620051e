"""Bench2Drive's closed-loop scores of one driven route, and NeuroNCAP's score of a stationary-obstacle
route; pure functions over a route's infractions and its driven states.

From Bench2Drive's leaderboard `statistics_manager.py` (read for the facts; this is our own code):
- driving score = route completion (%) x infraction penalty, the penalty being the product of one
  factor per infraction event: pedestrian collision 0.5, vehicle 0.6, static (layout) 0.65, red light
  0.7, stop sign 0.8 (a route with two vehicle collisions: 0.6^2);
- route deviation, agent blocked and timeout carry no penalty of their own: they end the route, and
  the completion stops where it was;
- a route is a success when its completion reaches 100 % without any infraction (Bench2Drive's
  "Perfect"; its success rate is the share of such routes).
Efficiency and comfort follow Bench2Drive's driving efficiency and smoothness in spirit: the ego's speed
relative to the moving traffic around it (%), and the share of 2 s windows of the driven 10 Hz states
inside nuPlan's comfort bounds (`metrics.plan_comfort`, NAVSIM's C) (%).

NeuroNCAP (stationary obstacle): 5 without a collision, else 4 x max(0, 1 - v_impact / v_ref), v_ref
being the ego's speed when the route starts (the impact speed of a car that did nothing).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from occvla.metrics.plan_comfort import is_comfortable
from occvla.metrics.plan_tracking import TrackedStates


class Infraction(enum.Enum):
    COLLISION_PEDESTRIAN = "collision_pedestrian"
    COLLISION_VEHICLE = "collision_vehicle"
    COLLISION_STATIC = "collision_static"
    RED_LIGHT = "red_light"
    STOP_SIGN = "stop_sign"

    @property
    def is_collision(self) -> bool:
        return self.name.startswith("COLLISION")


PENALTY = {
    Infraction.COLLISION_PEDESTRIAN: 0.5,
    Infraction.COLLISION_VEHICLE: 0.6,
    Infraction.COLLISION_STATIC: 0.65,
    Infraction.RED_LIGHT: 0.7,
    Infraction.STOP_SIGN: 0.8,
}


class RouteEnd(enum.Enum):
    """Why a route stopped (Bench2Drive's route statuses)."""

    COMPLETED = "completed"
    COLLISION = "collision"  # here a collision ends the route: the world's agents have no contact physics
    ROUTE_DEVIATION = "route deviation"
    BLOCKED = "agent blocked"
    TIMEOUT = "route timeout"
    POLICY_FAILURE = "policy failure"  # the policy's plan was unusable (non-finite, wrong length, an error)


@dataclass(frozen=True)
class InfractionEvent:
    kind: Infraction
    t_s: float
    detail: str  # what was hit / which line, for the failure list
    ego_speed_mps: float


def infraction_penalty(events: Sequence[InfractionEvent]) -> float:
    return float(np.prod([PENALTY[e.kind] for e in events])) if events else 1.0


def route_completion_pct(progress_m: float, length_m: float) -> float:
    if length_m <= 0:
        raise ValueError(f"a route's length must be positive, got {length_m}")
    return float(np.clip(100.0 * progress_m / length_m, 0.0, 100.0))


def driving_score(completion_pct: float, events: Sequence[InfractionEvent]) -> float:
    return completion_pct * infraction_penalty(events)


def is_success(completion_pct: float, events: Sequence[InfractionEvent]) -> bool:
    return completion_pct >= 100.0 - 1e-9 and not events


def neuroncap_score(events: Sequence[InfractionEvent], reference_speed_mps: float) -> float:
    collisions = [e for e in events if e.kind.is_collision]
    if not collisions:
        return 5.0
    if reference_speed_mps <= 0:
        return 0.0
    return 4.0 * max(0.0, 1.0 - collisions[0].ego_speed_mps / reference_speed_mps)


def efficiency_pct(ego_speeds: Sequence[float], traffic_speeds: Sequence[float | None]) -> float | None:
    """Mean over the steps with moving traffic around of ego speed / that traffic's mean speed (%)."""
    ratios = [e / t for e, t in zip(ego_speeds, traffic_speeds, strict=True) if t is not None and t > 0.5]
    return None if not ratios else 100.0 * float(np.mean(ratios))


COMFORT_WINDOW_STEPS = 21  # 2 s at 10 Hz


def comfort_pct(states: TrackedStates) -> float | None:
    """Share (%) of consecutive 2 s windows of the driven states inside the comfort bounds."""
    n = len(states.t_s)
    windows = range(0, n - COMFORT_WINDOW_STEPS + 1, COMFORT_WINDOW_STEPS - 1)
    flags = []
    for start in windows:
        part = slice(start, start + COMFORT_WINDOW_STEPS)
        flags.append(is_comfortable(TrackedStates(states.t_s[part], states.xy_T2[part], states.yaw_T[part],
                                                  states.speed_T[part], states.accel_lon_T[part],
                                                  states.accel_lat_T[part])))
    return None if not flags else 100.0 * float(np.mean(flags))
