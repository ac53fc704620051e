"""Traffic-light compliance (TLC {0, 1}, NAVSIM v2 after Hydra-MDP++): the ego must not drive onto the
stop line of a light that holds traffic. Pure function over typed inputs, in the plan's frame.

NAVSIM marks the lane connectors behind a red light as objects and fails any contact with them; here
the object is the light's painted stop line (its depth across the lanes it controls), which a car
running the light must cross. The light's state comes from the source's truth at every tracked step:
the synthetic world (version 2) has it; real nuScenes has no traffic-light state at all, so its
scenes carry no red lights and score TLC 1 (say so wherever a nuScenes TLC is reported).

Not a violation: touching the line while standing (a car waiting on the line is not running it), or
touching it already at t = 0 (the ego was on the line before this horizon began: it entered on an
earlier state, as a car caught by amber clears the junction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry.base import BaseGeometry

from occvla.metrics.ego_footprint import ego_box
from occvla.metrics.plan_tracking import TrackedStates

STOPPED_SPEED_MPS = 5e-3  # NAVSIM's: slower than this the ego stands


@dataclass(frozen=True, eq=False)
class RedLightStopLine:
    """A light's stop line (a polygon in the plan's frame) and, per tracked step (T,), whether the light
    holds traffic then (red, or red + amber where the source has that state)."""

    line: BaseGeometry
    holds_T: np.ndarray


def traffic_light_compliance(states: TrackedStates, red_lights: tuple[RedLightStopLine, ...]) -> float:
    for light in red_lights:
        if len(light.holds_T) < len(states.t_s):
            raise ValueError(f"a light's state covers {len(light.holds_T)} steps, the plan {len(states.t_s)}")
        if ego_box(states, 0).intersects(light.line):
            continue
        for k in np.nonzero(light.holds_T[: len(states.t_s)])[0]:
            if states.speed_T[k] >= STOPPED_SPEED_MPS and ego_box(states, int(k)).intersects(light.line):
                return 0.0
    return 1.0
