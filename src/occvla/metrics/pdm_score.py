"""A NAVSIM-style PDM score of one planned trajectory, on inputs a prepared frame has (agent boxes with
their logged futures, the drivable area, the route's centreline); pure functions over typed inputs.

Definitions follow NAVSIM's `pdm_scorer.py` (read for the facts; this is our own code):
- the plan is tracked at 10 Hz by a kinematic bicycle (`plan_tracking`), and every sub-score reads the
  tracked states, not the plan's poses;
- NC {0, 1/2, 1}: an at-fault collision with a vehicle, pedestrian or cyclist 0, with a static object
  1/2. At fault: the ego hits with its front, or hits an agent standing still, or hits sideways while
  off the drivable area; not at fault: the ego stands, the agent hits the ego's rear, or the agent
  already overlapped the ego at t = 0;
- DAC {0, 1}: every ego corner inside the drivable area at every step;
- TTC {0, 1}: 0 if the ego, projected at constant velocity 0 / 0.3 / 0.6 / 0.9 s ahead from any step,
  meets an agent ahead of it (at the agent's pose at that time);
- EP [0, 1]: the ego's progress along the route divided by the best of it and the expert's; 1 when
  that best is under 5 m (nothing to compare);
- C {0, 1}: NAVSIM's comfort bounds (`plan_comfort`);
- PDMS (v1) = NC x DAC x (5 TTC + 5 EP + 2 C) / 12.
NAVSIM v2's sub-scores (DDC, TLC, LK, HC, EC) and the EPDMS with its human filter are in `epdms`
(reading `pdm_lanes`, `pdm_traffic_light`, `plan_extended_comfort`); the scene carries their inputs as
optional fields, so a scene built without lanes or lights still scores v1 as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from shapely import LineString, Polygon
from shapely.geometry.base import BaseGeometry

from occvla.constants import EGO_LENGTH_M, EGO_WIDTH_M
from occvla.metrics.ego_footprint import box as box  # re-exported: callers of pdm_score.box
from occvla.metrics.ego_footprint import ego_box
from occvla.metrics.pdm_lanes import ScoredLane
from occvla.metrics.pdm_traffic_light import RedLightStopLine
from occvla.metrics.plan_comfort import is_comfortable
from occvla.metrics.plan_tracking import TRACK_DT_S, TrackedStates

STOPPED_SPEED_MPS = 5e-3  # NAVSIM's: slower than this the ego (or an agent) stands
TTC_OFFSETS_S = (0.0, 0.3, 0.6, 0.9)
AHEAD_HALF_ANGLE_RAD = math.radians(30.0)  # an agent is "ahead" within this bearing of the ego's heading
PROGRESS_MIN_M = 5.0  # below this best progress EP is 1
WEIGHTS = {"ttc": 5.0, "ep": 5.0, "c": 2.0}


@dataclass(frozen=True)
class ScoredAgent:
    """One agent's box over the tracked times (same length as the tracked states), in the plan's frame."""

    xy_T2: np.ndarray
    yaw_T: np.ndarray
    speed_T: np.ndarray
    length: float
    width: float
    dynamic: bool  # a vehicle, pedestrian or cyclist; False: a static object (barrier, cone)

    @cached_property
    def boxes_T(self) -> np.ndarray:
        """Its footprint at every step, built once: every proposal scored in the scene reads them."""
        c, s = np.cos(self.yaw_T), np.sin(self.yaw_T)
        half = np.array([(1, 1), (1, -1), (-1, -1), (-1, 1)]) * (self.length / 2, self.width / 2)  # (4, 2)
        x = self.xy_T2[:, None, 0] + c[:, None] * half[:, 0] - s[:, None] * half[:, 1]
        y = self.xy_T2[:, None, 1] + s[:, None] * half[:, 0] + c[:, None] * half[:, 1]
        return shapely.polygons(np.stack([x, y], axis=2))

    @property
    def radius_m(self) -> float:
        return math.hypot(self.length, self.width) / 2


@dataclass(frozen=True)
class ScoringScene:
    """What a plan is scored against, in the plan's frame. The fields after `route_xy` feed NAVSIM v2's
    sub-scores only; left empty, those sub-scores have nothing to check and score 1."""

    agents: tuple[ScoredAgent, ...]
    drivable: BaseGeometry  # the drivable area, in the plan's frame
    route_xy: np.ndarray  # the route's centreline (N, 2), in driving order
    lanes: tuple[ScoredLane, ...] = ()  # every lane with its driving direction (DDC, LK)
    intersection: BaseGeometry | None = None  # where DDC and LK do not apply (turns cross lanes there)
    red_lights: tuple[RedLightStopLine, ...] = ()  # stop lines with the light's state (TLC); none on nuScenes
    speed_limit_mps: float | None = None  # the posted limit where the source has one (the expert's speeds)


@dataclass(frozen=True)
class PDMSubScores:
    nc: float
    dac: float
    ttc: float
    ep: float
    c: float

    @property
    def pdms(self) -> float:
        weighted = (WEIGHTS["ttc"] * self.ttc + WEIGHTS["ep"] * self.ep + WEIGHTS["c"] * self.c) / sum(WEIGHTS.values())
        return self.nc * self.dac * weighted


def _ego_box(states: TrackedStates, k: int, shift_m: float = 0.0) -> Polygon:
    return ego_box(states, k, shift_m)


def _agent_box(agent: ScoredAgent, k: int) -> Polygon:
    return agent.boxes_T[min(k, len(agent.yaw_T) - 1)]


def _apart(centre_xy: np.ndarray, agent: ScoredAgent, k: int) -> bool:
    """Too far apart for the boxes to touch (their bounding circles do not meet): skips the polygon test."""
    gap = centre_xy - agent.xy_T2[min(k, len(agent.yaw_T) - 1)]
    return math.hypot(gap[0], gap[1]) > _EGO_RADIUS_M + agent.radius_m


def _relative(states: TrackedStates, k: int, agent: ScoredAgent, j: int) -> tuple[float, float]:
    """The agent's centre in the ego frame at step k (agent at its step j)."""
    j = min(j, len(agent.yaw_T) - 1)
    dx, dy = agent.xy_T2[j] - states.xy_T2[k]
    c, s = math.cos(states.yaw_T[k]), math.sin(states.yaw_T[k])
    return float(c * dx + s * dy), float(-s * dx + c * dy)


def _is_ahead(states: TrackedStates, k: int, agent: ScoredAgent, j: int) -> bool:
    x, y = _relative(states, k, agent, j)
    return x > 0 and abs(math.atan2(y, x)) <= AHEAD_HALF_ANGLE_RAD


def _front_edge(states: TrackedStates, k: int):
    yaw = float(states.yaw_T[k])
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = states.xy_T2[k]
    half_l, half_w = EGO_LENGTH_M / 2, EGO_WIDTH_M / 2
    return LineString([(x + c * half_l - s * half_w, y + s * half_l + c * half_w),
                       (x + c * half_l + s * half_w, y + s * half_l - c * half_w)])


_EGO_RADIUS_M = math.hypot(EGO_LENGTH_M, EGO_WIDTH_M) / 2


def _may_touch(states: TrackedStates, agent: ScoredAgent, reach_m: float = 0.0) -> bool:
    """Could the two boxes meet at some step (their bounding circles, the ego's grown by reach_m)?
    A cheap filter before the polygon tests, which dominate the score's time."""
    n = min(len(states.t_s), len(agent.yaw_T))
    gap = np.linalg.norm(states.xy_T2[:n] - agent.xy_T2[:n], axis=1)
    return bool(gap.min() <= _EGO_RADIUS_M + math.hypot(agent.length, agent.width) / 2 + reach_m)


def no_at_fault_collision(states: TrackedStates, scene: ScoringScene) -> float:
    score = 1.0
    for agent in (a for a in scene.agents if _may_touch(states, a)):
        if _ego_box(states, 0).intersects(_agent_box(agent, 0)):
            continue  # already overlapping when the plan starts: not the plan's doing
        for k in range(len(states.t_s)):
            if _apart(states.xy_T2[k], agent, k):
                continue
            other = _agent_box(agent, k)
            if not _ego_box(states, k).intersects(other):
                continue
            if states.speed_T[k] < STOPPED_SPEED_MPS:
                break  # the ego stands: it is hit, not hitting
            agent_still = agent.speed_T[min(k, len(agent.speed_T) - 1)] < STOPPED_SPEED_MPS
            front = _front_edge(states, k).intersects(other)
            rear = _relative(states, k, agent, k)[0] < -EGO_LENGTH_M / 2
            lateral_off_road = not rear and not scene.drivable.covers(_ego_box(states, k))
            if agent_still or front or lateral_off_road:
                score = min(score, 0.0 if agent.dynamic else 0.5)
            break  # an agent counts once, at its first contact
    return score


def drivable_area_compliance(states: TrackedStates, scene: ScoringScene) -> float:
    return float(all(scene.drivable.covers(_ego_box(states, k)) for k in range(len(states.t_s))))


def time_to_collision(states: TrackedStates, scene: ScoringScene) -> float:
    reach = float(states.speed_T.max()) * max(TTC_OFFSETS_S) + float(np.abs(np.diff(states.xy_T2, axis=0)).sum())
    candidates = [a for a in scene.agents if _may_touch(states, a, reach)]
    start_overlaps = {i for i, a in enumerate(candidates) if _ego_box(states, 0).intersects(_agent_box(a, 0))}
    for k in range(len(states.t_s)):
        v = float(states.speed_T[k])
        if v < STOPPED_SPEED_MPS:
            continue
        heading = np.array([math.cos(states.yaw_T[k]), math.sin(states.yaw_T[k])])
        for offset in TTC_OFFSETS_S:
            j = k + int(round(offset / TRACK_DT_S))
            centre = states.xy_T2[k] + v * offset * heading
            near = [a for i, a in enumerate(candidates) if i not in start_overlaps and not _apart(centre, a, j)]
            if not near:
                continue
            projected = _ego_box(states, k, shift_m=v * offset)
            for agent in near:
                if projected.intersects(_agent_box(agent, j)) and _is_ahead(states, k, agent, j):
                    return 0.0
    return 1.0


def route_progress_m(xy_T2: np.ndarray, route_xy: np.ndarray) -> float:
    """Arc length along the route between the projections of the first and the last position."""
    route = np.asarray(route_xy, dtype=np.float64)
    seg = np.diff(route, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])

    def station(p):
        rel = p - route[:-1]
        u = np.clip(np.einsum("ij,ij->i", rel, seg) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
        foot = route[:-1] + seg * u[:, None]
        best = int(np.argmin(np.linalg.norm(foot - p, axis=1)))
        return cum[best] + u[best] * seg_len[best]

    return float(station(np.asarray(xy_T2[-1])) - station(np.asarray(xy_T2[0])))


def ego_progress(agent_progress_m: float, expert_progress_m: float) -> float:
    best = max(agent_progress_m, expert_progress_m)
    if best < PROGRESS_MIN_M:
        return 1.0
    return float(np.clip(agent_progress_m / best, 0.0, 1.0))


def score_plan(states: TrackedStates, scene: ScoringScene, expert_progress_m: float) -> PDMSubScores:
    """Every sub-score of one tracked plan; `expert_progress_m`: the expert's progress on the same route."""
    nc, dac = no_at_fault_collision(states, scene), drivable_area_compliance(states, scene)
    progress = route_progress_m(states.xy_T2, scene.route_xy)
    # EP counts only for a plan that passes the multiplicative checks (NAVSIM zeroes it otherwise)
    ep = ego_progress(progress, expert_progress_m) if nc * dac > 0 else 0.0
    return PDMSubScores(nc=nc, dac=dac, ttc=time_to_collision(states, scene), ep=ep, c=is_comfortable(states))
