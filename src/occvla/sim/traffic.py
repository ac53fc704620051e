"""Who else is on the road: the agents of one scene (a blocker, moving traffic both ways, a slow lead,
cyclists, parked cars, walkers, zebra pedestrians, queues on the crossing road), spawned from the
scene's generator in a fixed order, so a scene depends only on its seed and index."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from occvla.sim.agents import (
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONE,
    MOTORCYCLE,
    PEDESTRIAN,
    TRUCK,
    Agent,
    AgentClass,
    Motion,
    spawn_positions,
)
from occvla.sim.ego import Ego
from occvla.sim.world import LANE_WIDTH_M, SHOULDER_WIDTH_M, SIDEWALK_WIDTH_M, Layout

BLOCKER_PROB = 0.6
SLOW_LEAD_PROB = 0.5
PARK_CLEARANCE_M = 8.0
CROSSING_PROB = 0.6
TRAFFIC_SPACING_M = 45.0  # mean spacing of moving vehicles per lane


def _cross_corridor(lay: Layout) -> tuple[float, float] | None:
    """x range of the crossing road (with its sidewalks' kerbs), or None without an intersection."""
    if lay.intersection_x is None:
        return None
    return (lay.intersection_x - lay.cross_half_width, lay.intersection_x + lay.cross_half_width)


def _in_cross_corridor(lay: Layout, x: float, margin: float) -> bool:
    corridor = _cross_corridor(lay)
    return corridor is not None and corridor[0] - margin <= x <= corridor[1] + margin


def _vehicle_class(rng: np.random.Generator):
    r = rng.random()
    return CAR if r < 0.72 else TRUCK if r < 0.84 else BUS if r < 0.92 else MOTORCYCLE


@dataclass(frozen=True)
class TrafficStyle:
    """How the causal world (version 2) departs from version 1's traffic when spawning: vehicle
    speeds tied to the limit by class (trucks and buses are the slow ones), a slow lead that is a
    truck or bus, and zebra pedestrians that step out once the ego is within sight."""

    vehicle_limit_factor: Callable[[np.random.Generator, AgentClass], float]
    slow_lead_class: Callable[[np.random.Generator], AgentClass]
    crossing_trigger_m: tuple[float, float]
    crossing_prob: float = CROSSING_PROB
    traffic_spacing_m: float = TRAFFIC_SPACING_M
    blocker_x_range: tuple[float, float] | None = None  # where a blocker may stand (None: version 1's)


def spawn_agents(rng: np.random.Generator, lay: Layout, ego: Ego, length: float,
           style: TrafficStyle | None = None) -> list[Agent]:
    agents: list[Agent] = []
    blocker_lane, blocker_x = None, None
    upper = length * 0.55 if lay.intersection_x is None else lay.intersection_entry_x() - 70.0
    if lay.n_forward >= 2 and rng.random() < BLOCKER_PROB and upper > 50.0:
        blocker_lane = int(rng.integers(lay.n_forward))
        lo, hi = 50.0, upper
        if style is not None and style.blocker_x_range is not None and style.blocker_x_range[0] < upper:
            lo, hi = style.blocker_x_range[0], min(style.blocker_x_range[1], upper)
        blocker_x = float(rng.uniform(lo, hi))
        y = lay.forward_lane_y(blocker_lane)
        if rng.random() < 0.5:
            cls = CAR if rng.random() < 0.6 else TRUCK
            agents.append(Agent(cls, Motion.PARKED, blocker_x, y, 0.0, parked=False))
        else:  # construction: barriers across the lane behind a taper of cones
            for dy in (-0.8, 0.8):
                agents.append(Agent(BARRIER, Motion.PARKED, blocker_x, y + dy, math.pi / 2))
            for k, back in enumerate((4.0, 8.0, 12.0)):
                side = 1.0 if rng.random() < 0.5 else -1.0
                agents.append(Agent(CONE, Motion.PARKED, blocker_x - back, y + side * (1.3 - 0.4 * k), 0.0))
    # moving traffic, both directions
    for direction, n_lanes in ((1.0, lay.n_forward), (-1.0, lay.n_backward)):
        for lane in range(n_lanes):
            y = lay.forward_lane_y(lane) if direction > 0 else lay.backward_lane_y(lane)
            spacing = TRAFFIC_SPACING_M if style is None else style.traffic_spacing_m
            count = int(rng.poisson((length + 40) / spacing))
            for s in spawn_positions(rng, -40.0, length, count, 14.0):
                if direction > 0 and lane == ego.lane and abs(s - ego.x) < 20.0:
                    continue
                if blocker_x is not None and direction > 0 and lane == blocker_lane and abs(s - blocker_x) < 15.0:
                    continue
                cls = _vehicle_class(rng)
                slow = rng.random() < 0.3
                v_des = float(rng.uniform(3.0, 6.0) if slow else rng.uniform(8.0, 14.0))
                factor = None
                if style is not None:
                    factor = style.vehicle_limit_factor(rng, cls)
                    v_des = factor * ego.v
                agents.append(Agent(cls, Motion.LANE, s, y, 0.0 if direction > 0 else math.pi, v=v_des, v_des=v_des,
                                    direction=direction, limit_factor=factor))
    # a slow vehicle ahead of the ego in its lane: follow it, or overtake when a lane is free
    if rng.random() < SLOW_LEAD_PROB:
        s = ego.x + float(rng.uniform(25.0, 70.0))
        v = float(rng.uniform(2.5, 6.0))
        lane_y = lay.forward_lane_y(ego.lane)
        agents[:] = [a for a in agents if not (abs(a.y - lane_y) < 0.1 and abs(a.x - s) < 14.0)]
        if style is None:
            agents.append(Agent(_vehicle_class(rng), Motion.LANE, s, lane_y, 0.0, v=v, v_des=v))
        else:
            factor = v / 13.0 + 0.25  # 0.44-0.71 of the limit
            agents.append(Agent(style.slow_lead_class(rng), Motion.LANE, s, lane_y, 0.0, v=factor * ego.v,
                                v_des=factor * ego.v, limit_factor=factor))
    # bicycles ride on the right shoulder; cars and motorcycles park on the left one
    shoulder_r = -lay.n_forward * LANE_WIDTH_M - SHOULDER_WIDTH_M / 2
    shoulder_l = lay.n_backward * LANE_WIDTH_M + SHOULDER_WIDTH_M / 2
    for s in spawn_positions(rng, -20.0, length, int(rng.poisson(length / 120)), 20.0):
        v = float(rng.uniform(3.5, 6.0))
        agents.append(Agent(BICYCLE, Motion.LANE, s, shoulder_r, 0.0, v=v, v_des=v))
    for s in spawn_positions(rng, -40.0, length, int(rng.poisson(length / 30)), 7.0):
        if _in_cross_corridor(lay, s, PARK_CLEARANCE_M):
            continue  # nobody parks in the intersection
        cls = MOTORCYCLE if rng.random() < 0.12 else CAR
        yaw = math.pi if rng.random() < 0.8 else 0.0
        agents.append(Agent(cls, Motion.PARKED, s, shoulder_l, yaw, parked=True, ridden=False))
    # pedestrians on both sidewalks, parked bicycles and the odd barrier at the kerb
    for side in (-1.0, 1.0):
        edge = lay.road_right_y if side < 0 else lay.road_left_y
        walk_y = edge + side * SIDEWALK_WIDTH_M / 2
        for s in spawn_positions(rng, -40.0, length, int(rng.poisson(length / 22)), 3.0):
            moving = rng.random() < 0.7
            v = float(rng.uniform(1.0, 1.6)) if moving else 0.0
            yaw = 0.0 if rng.random() < 0.5 else math.pi
            if _in_cross_corridor(lay, s, 1.0):
                continue
            agents.append(Agent(PEDESTRIAN, Motion.SIDEWALK, s, walk_y + float(rng.uniform(-0.8, 0.8)), yaw, v=v, v_des=v,
                                walk_block=_cross_corridor(lay)))
        for s in spawn_positions(rng, -40.0, length, int(rng.poisson(length / 90)), 5.0):
            if _in_cross_corridor(lay, s, 1.0):
                continue
            agents.append(Agent(BICYCLE, Motion.PARKED, s, edge + side * (SIDEWALK_WIDTH_M + 0.9), math.pi / 2,
                                ridden=False))
        for s in spawn_positions(rng, -40.0, length, int(rng.poisson(length / 150)), 5.0):
            if _in_cross_corridor(lay, s, 1.0):
                continue
            agents.append(Agent(BARRIER if rng.random() < 0.5 else CONE, Motion.PARKED, s, edge + side * 0.6, 0.0))
    # pedestrians crossing at the zebra, triggered by the ego approaching
    if rng.random() < (CROSSING_PROB if style is None else style.crossing_prob):
        for _ in range(int(rng.integers(1, 4))):
            from_right = rng.random() < 0.5
            y0 = lay.road_right_y - 0.3 if from_right else lay.road_left_y + 0.3
            y1 = lay.road_left_y + 0.3 if from_right else lay.road_right_y - 0.3
            v = float(rng.uniform(1.2, 1.6))
            agents.append(Agent(PEDESTRIAN, Motion.CROSSING, lay.crosswalk_x + float(rng.uniform(-1.5, 1.5)), y0,
                                math.pi / 2 if from_right else -math.pi / 2, v=0.0, v_des=v,
                                trigger_m=float(rng.uniform(*(style.crossing_trigger_m if style else (55.0, 80.0)))),
                                cross_to_y=y1))
    # queues on the crossing road, stopped at its stop lines
    if lay.intersection_x is not None:
        for direction, x, stop_y, lo, hi in (
            (1.0, lay.intersection_x + 0.5 * LANE_WIDTH_M, lay.road_right_y - 1.0, lay.road_right_y - 70.0, lay.road_right_y - 6.0),
            (-1.0, lay.intersection_x - 0.5 * LANE_WIDTH_M, lay.road_left_y + 1.0, lay.road_left_y + 6.0, lay.road_left_y + 70.0),
        ):
            for s in spawn_positions(rng, lo, hi, int(rng.integers(0, 4)), 9.0):
                v = float(rng.uniform(4.0, 9.0))
                agents.append(Agent(_vehicle_class(rng), Motion.LANE, x, s, direction * math.pi / 2, v=v, v_des=v,
                                    axis=1, direction=direction, stop_at=stop_y))
    return agents


