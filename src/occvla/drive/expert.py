"""A rule-based expert with privileged state, in the spirit of PDM-Closed (Dauner et al., "Parting with
Misconceptions about Learning-based Vehicle Motion Planning"): along the route's centreline, shifted
sideways by a few offsets, an intelligent driver model (IDM) drives towards a few target speeds and
stops behind whatever the scene's logged futures put on its path (agents, a held stop line); every
proposal becomes a 6-waypoint plan, tracked by the same bicycle model and scored by the same PDM
scorer as any policy, and the best is the expert's plan: best by PDMS with lane keeping added at NAVSIM
v2's weight (2, beside EP's and TTC's 5, C's 2), as NAVSIM v2's scorer ranks PDM-Closed's proposals.
By PDMS alone a proposal 1 m inside a turn won by its few per cent more progress along the route and
held that offset for the whole horizon, failing LK (the expert's LK of 0.964 in world 2). It is EP's normaliser (NAVSIM's
"best of the expert's and the agent's progress") and the ceiling row of the PDM tables.

Privileged: it reads the scene's truth (every agent's logged future, the light's future state), which
no policy sees; it is the bar a policy can approach, not a baseline it competes with on equal terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely import LineString

from occvla.constants import EGO_LENGTH_M, EGO_WIDTH_M, FUTURE_STEPS, KEYFRAME_DT_S
from occvla.metrics.pdm_lanes import lane_keeping
from occvla.metrics.pdm_score import (
    WEIGHTS,
    PDMSubScores,
    ScoringScene,
    drivable_area_compliance,
    ego_progress,
    no_at_fault_collision,
    route_progress_m,
    time_to_collision,
)
from occvla.metrics.plan_comfort import is_comfortable
from occvla.metrics.plan_tracking import TRACK_DT_S, TrackedStates, track_plan

LATERAL_OFFSETS_M = (-1.0, 0.0, 1.0)  # PDM-Closed's centreline offsets
SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the limit, PDM-Closed's target speeds
UNPOSTED_LIMIT_MPS = 50.0 / 3.6  # where the source posts no limit (world 1, nuScenes): an urban 50 km/h
# IDM as PDM-Closed sets it, but a 2 m standstill gap (PDM-Closed: 1 m): the tracker's overshoot and
# TTC's 0.9 s projection both need a little more room than the model's own gap
IDM_ACCEL_MPS2 = 1.5
IDM_DECEL_MPS2 = 3.0
IDM_HEADWAY_S = 1.5
IDM_MIN_GAP_M = 2.0
IDM_EXPONENT = 4.0
# The IDM's braking is capped at a comfortable deceleration: uncapped it asks for 5-7 m/s^2 in the first
# second behind a standing car (its interaction term explodes at short gaps), past nuPlan's -4.05 m/s^2
# comfort bound, and the smooth-reference tracker follows it. 3.5 leaves room for the tracker and the
# Savitzky-Golay filter, which round a step in acceleration into a slightly deeper trough.
COMFORT_BRAKE_MPS2 = 3.5
MAX_BRAKE_MPS2 = 6.0  # what the IDM may ask for in an emergency (the tracker's limit)
CORRIDOR_MARGIN_M = 0.5  # an obstacle this close beside the ego's path blocks it
PDMS_TIE = 0.01
LANE_KEEPING_WEIGHT = 2.0  # NAVSIM v2's lane_keeping weight, beside PDMS's ttc 5, ep 5, comfort 2


@dataclass(frozen=True)
class ExpertProposal:
    lateral_offset_m: float
    target_speed_mps: float
    plan_T2: np.ndarray  # 6 waypoints at 0.5 s, in the scene's frame
    states: TrackedStates
    progress_m: float
    scores: PDMSubScores
    lane_keeping: float  # LK {0, 1} (1 where the scene has no lanes)

    @property
    def ranking(self) -> float:
        """What the expert maximises: PDMS with LK as one more weighted term."""
        s = self.scores
        weighted = (WEIGHTS["ttc"] * s.ttc + WEIGHTS["ep"] * s.ep + WEIGHTS["c"] * s.c
                    + LANE_KEEPING_WEIGHT * self.lane_keeping) / (sum(WEIGHTS.values()) + LANE_KEEPING_WEIGHT)
        return s.nc * s.dac * weighted


@dataclass(frozen=True)
class ExpertPlan:
    best: ExpertProposal
    proposals: tuple[ExpertProposal, ...]

    @property
    def normaliser_progress_m(self) -> float:
        """The expert's progress for EP, counted only if its plan passes the multiplicative checks
        (NAVSIM masks the expert's progress the same way)."""
        return self.best.progress_m if self.best.scores.nc * self.best.scores.dac > 0 else 0.0


def _centreline(route_xy: np.ndarray) -> LineString:
    route = np.asarray(route_xy, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(route, axis=0), axis=1) > 1e-6])
    if keep.sum() < 2:
        raise ValueError("the scene's route has no length: the expert has nothing to follow")
    return LineString(route[keep])


def _blocking(path: LineString, scene: ScoringScene, steps: int) -> list[list[tuple[float, float]]]:
    """Per tracked step, (station of its nearest edge along the path, speed along the path) of every
    obstacle on the path's corridor then: agents at their logged poses, held stop lines."""
    half_width = EGO_WIDTH_M / 2 + CORRIDOR_MARGIN_M
    corridor = path.buffer(half_width)
    out: list[list[tuple[float, float]]] = [[] for _ in range(steps)]
    for agent in scene.agents:
        idx = np.minimum(np.arange(steps), len(agent.yaw_T) - 1)
        # the cheap test first: a centre farther from the path than the corridor and the agent's radius
        close = shapely.distance(path, shapely.points(agent.xy_T2[idx])) <= half_width + agent.radius_m
        for k in np.nonzero(close)[0]:
            j = int(idx[k])
            footprint = agent.boxes_T[j]
            if not corridor.intersects(footprint):
                continue
            stations = shapely.line_locate_point(path, shapely.points(np.array(footprint.exterior.coords)))
            near = float(stations.min())
            tangent = np.subtract(*[np.array(path.interpolate(near + d).coords[0]) for d in (0.5, -0.5)])
            heading = np.arctan2(tangent[1], tangent[0])
            out[k].append((near, max(0.0, float(agent.speed_T[j] * np.cos(agent.yaw_T[j] - heading)))))
    for light in scene.red_lights:
        if not corridor.intersects(light.line):
            continue
        near = float(shapely.line_locate_point(path, shapely.points(np.array(light.line.exterior.coords))).min())
        for k in range(min(steps, len(light.holds_T))):
            if light.holds_T[k]:
                out[k].append((near, 0.0))
    return out


def _idm_stations(speed_mps: float, target_mps: float, blocking: list[list[tuple[float, float]]],
                  max_brake_mps2: float) -> np.ndarray:
    """The ego's station along the path at every tracked step, driven by the IDM braking at most
    `max_brake_mps2`."""
    s, v = 0.0, float(speed_mps)
    stations = [s]
    for k in range(len(blocking) - 1):
        front = s + EGO_LENGTH_M / 2
        ahead = [(near, u) for near, u in blocking[k] if near > s]  # behind the ego's centre: passed
        free = 1.0 - (v / max(target_mps, 1e-3)) ** IDM_EXPONENT
        interaction = 0.0
        if ahead:
            near, lead_v = min(ahead)
            gap = max(near - front, 0.1)
            wanted = IDM_MIN_GAP_M + v * IDM_HEADWAY_S + v * (v - lead_v) / (2 * np.sqrt(IDM_ACCEL_MPS2 * IDM_DECEL_MPS2))
            interaction = (max(wanted, 0.0) / gap) ** 2
        a = float(np.clip(IDM_ACCEL_MPS2 * (free - interaction), -max_brake_mps2, IDM_ACCEL_MPS2))
        v_next = max(v + a * TRACK_DT_S, 0.0)
        s += (v + v_next) / 2 * TRACK_DT_S
        v = v_next
        stations.append(s)
    return np.array(stations)


def _closest_gap_m(stations: np.ndarray, blocking: list[list[tuple[float, float]]]) -> float:
    """The smallest gap, over the horizon, between the ego's front at `stations` and the nearest
    obstacle still ahead of its centre (infinite where nothing blocks the path)."""
    gaps = [near - (s + EGO_LENGTH_M / 2) for s, step in zip(stations, blocking, strict=True) for near, _ in step if near > s]
    return min(gaps, default=float("inf"))


def _speed_profile(speed_mps: float, target_mps: float, blocking: list[list[tuple[float, float]]]) -> np.ndarray:
    """The proposal's stations: the IDM capped at a comfortable deceleration, unless that cap would
    let the ego close in below the IDM's own standstill gap; only then may it brake as hard as the
    tracker allows (a comfortable stop that cannot keep clear is no option: NC outweighs C)."""
    comfortable = _idm_stations(speed_mps, target_mps, blocking, COMFORT_BRAKE_MPS2)
    if _closest_gap_m(comfortable, blocking) >= IDM_MIN_GAP_M:
        return comfortable
    return _idm_stations(speed_mps, target_mps, blocking, MAX_BRAKE_MPS2)


def expert_plan(scene: ScoringScene, speed_mps: float) -> ExpertPlan:
    """The expert's best proposal for this scene from the current speed, and every proposal it scored."""
    centreline = _centreline(scene.route_xy)
    limit = scene.speed_limit_mps if scene.speed_limit_mps is not None else UNPOSTED_LIMIT_MPS
    per_step = round(KEYFRAME_DT_S / TRACK_DT_S)
    steps = FUTURE_STEPS * per_step + 1
    drafts = []
    for offset in LATERAL_OFFSETS_M:
        path = centreline if offset == 0.0 else centreline.offset_curve(offset)
        start = float(path.project(shapely.Point(0.0, 0.0)))
        blocking = [[(near - start, u) for near, u in step] for step in _blocking(path, scene, steps)]
        for fraction in SPEED_FRACTIONS:
            stations = start + _speed_profile(speed_mps, fraction * limit, blocking)
            plan = np.array([path.interpolate(float(stations[(i + 1) * per_step])).coords[0]
                             for i in range(FUTURE_STEPS)])
            states = track_plan(plan, speed_mps)
            nc, dac = no_at_fault_collision(states, scene), drivable_area_compliance(states, scene)
            drafts.append((offset, fraction * limit, plan, states, route_progress_m(states.xy_T2, scene.route_xy), nc, dac))
    # EP among the proposals as NAVSIM normalises it: by the best progress of those that pass NC and DAC
    best_progress = max((d[4] for d in drafts if d[5] * d[6] > 0), default=0.0)
    proposals = []
    for offset, target, plan, states, progress, nc, dac in drafts:
        ep = ego_progress(progress, best_progress) if nc * dac > 0 else 0.0
        scores = PDMSubScores(nc=nc, dac=dac, ttc=time_to_collision(states, scene), ep=ep, c=is_comfortable(states))
        lk = lane_keeping(states, scene.lanes, scene.route_xy, scene.intersection)
        proposals.append(ExpertProposal(offset, target, plan, states, progress, scores, lk))
    # a ranking within PDMS_TIE of the best is a tie (EP moves by tenths of a percent with the tracker's
    # path through an offset): the proposal nearer the centreline wins it, then the one further along
    top = max(p.ranking for p in proposals)
    best = min((p for p in proposals if p.ranking >= top - PDMS_TIE),
               key=lambda p: (abs(p.lateral_offset_m), -p.progress_m))
    return ExpertPlan(best, tuple(proposals))
