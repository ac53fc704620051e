"""One scene end to end in world coordinates: layout, agents, the ego, and the per-frame truth.

`simulate_scene(seed, scene_index, frames)` is a pure function of its arguments: rendering and
file writing read its result, so worker count can never change what a scene contains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.core.meta_action import MetaAction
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
    Motion,
    spawn_positions,
    step_agent,
)
from occvla.sim.ego import LC_DURATION_S, Ego
from occvla.sim.intent import intent_at
from occvla.sim.occupancy import Box
from occvla.sim.world import (
    GROUND_TOP_Z,
    LANE_WIDTH_M,
    SHOULDER_WIDTH_M,
    SIDEWALK_WIDTH_M,
    Layout,
    Turn,
    make_layout,
)

V_DES_RANGE_MPS = (8.0, 13.0)
V0_RANGE_MPS = (5.0, 12.0)
INTERSECTION_PROB = 0.6
INTERSECTION_MIN_X_M = 70.0
EXPECTED_SPEED_FRACTION = 0.75
BLOCKER_PROB = 0.6
SLOW_LEAD_PROB = 0.5
PARK_CLEARANCE_M = 8.0
CROSSING_PROB = 0.6
TRAFFIC_SPACING_M = 45.0  # mean spacing of moving vehicles per lane
FEATURE_CAP_M = 80.0  # distances in the truth features are capped here ("nothing in view")
ARROW_VISIBLE_M = 50.0  # the nearer arrow is painted ~18 m before the stop line


@dataclass
class SceneSim:
    scene_index: int
    layout: Layout
    ego_poses: list[tuple[float, float, float]]  # per frame (x, y, yaw), global
    ego_speeds: list[float]
    agents: list[Agent]  # each with .history per frame
    intents: list[MetaAction]  # per frame
    features: list[dict[str, float]]  # per frame: true visible scene features
    num_frames: int


def scene_rng(seed: int, scene_index: int) -> np.random.Generator:
    return np.random.default_rng([seed, scene_index, 0x5CE4E])


def simulate_scene(seed: int, scene_index: int, frames: int) -> SceneSim:
    rng = scene_rng(seed, scene_index)
    duration = frames * KEYFRAME_DT_S
    v_des = float(rng.uniform(*V_DES_RANGE_MPS))
    length = (V_DES_RANGE_MPS[1] + 1) * (duration + FUTURE_STEPS * KEYFRAME_DT_S) + 80.0
    with_inter = bool(rng.random() < INTERSECTION_PROB)
    # reached around a third of the way through the scene (the ego averages below its desired speed)
    inter_x = max(INTERSECTION_MIN_X_M, EXPECTED_SPEED_FRACTION * v_des * duration * float(rng.uniform(0.3, 0.55)))
    layout = make_layout(rng, length, with_inter, inter_x)
    lane = int(rng.integers(layout.n_forward))
    route = Turn.NONE
    if layout.intersection_x is not None:
        route = layout.lane_turns[int(rng.integers(layout.n_forward))]
    ego = Ego(layout, lane, float(rng.uniform(*V0_RANGE_MPS)), v_des, route)
    agents = _spawn(rng, layout, ego, length)
    for a in agents:
        a.record()
    features = [_features(ego, agents)]
    speeds = [ego.v]
    # FUTURE_STEPS extra steps so every written frame has a complete 3 s truth window.
    for _ in range(frames - 1 + FUTURE_STEPS):
        extra = [ego.as_obstacle()]  # followers see the ego in its lane, also while it turns away
        to_cw = layout.crosswalk_x - ego.x if ego.phase == "main" else -1.0
        ego.step(agents)
        for a in agents:
            step_agent(a, agents, extra, KEYFRAME_DT_S, to_cw)
            a.record()
        features.append(_features(ego, agents))
        speeds.append(ego.v)
    intents = [intent_at(ego.log, t) for t in range(frames)]
    for a in agents:
        del a.history[frames:]
    return SceneSim(scene_index, layout, ego.poses[:frames], speeds[:frames], agents, intents, features[:frames], frames)


def _features(ego: Ego, agents: list[Agent]) -> dict[str, float]:
    lay = ego.layout
    gap, v_lead, static = ego.lead(ego.y, agents) if ego.phase == "main" else (None, 0.0, False)
    to_inter = FEATURE_CAP_M
    if lay.intersection_x is not None and ego.phase == "main":
        to_inter = min(FEATURE_CAP_M, max(-FEATURE_CAP_M, lay.intersection_entry_x() - ego.x))
    to_cw = lay.crosswalk_x - ego.x if ego.phase == "main" else FEATURE_CAP_M
    # painted arrows can only be read once the ego is near the intersection
    near = lay.intersection_x is not None and 0.0 <= to_inter <= ARROW_VISIBLE_M
    arrow = lay.lane_turns[ego.lane] if ego.phase == "main" and near else Turn.NONE
    left_ok = ego.lane > 0 and ego.phase == "main" and ego.lane_free(ego.lane - 1, agents)
    right_ok = ego.lane + 1 < lay.n_forward and ego.phase == "main" and ego.lane_free(ego.lane + 1, agents)
    stop = ego.stop_distance(agents)
    return {
        "ego_speed": ego.v,
        "lead_gap": FEATURE_CAP_M if gap is None else min(gap, FEATURE_CAP_M),
        "lead_speed": ego.v if gap is None else v_lead,
        "lead_static": float(static),
        "left_lane_free": float(left_ok),
        "right_lane_free": float(right_ok),
        "lanes_left": float(ego.lane),
        "lanes_right": float(lay.n_forward - 1 - ego.lane),
        "crosswalk_blocked": float(ego.crosswalk_blocked(agents)),
        "to_crosswalk": float(np.clip(to_cw, -FEATURE_CAP_M, FEATURE_CAP_M)),
        "to_intersection": float(to_inter),
        "arrow_left": float(arrow == Turn.LEFT),
        "arrow_straight": float(arrow == Turn.STRAIGHT),
        "arrow_right": float(arrow == Turn.RIGHT),
        "turning": float(ego.phase == "arc"),
        "lane_change_progress": 0.0 if ego.lc is None else float(min(ego.lc.elapsed_s / LC_DURATION_S, 1.0)),
        "stop_distance": FEATURE_CAP_M if stop is None else float(np.clip(stop, -FEATURE_CAP_M, FEATURE_CAP_M)),
    }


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


def _spawn(rng: np.random.Generator, lay: Layout, ego: Ego, length: float) -> list[Agent]:
    agents: list[Agent] = []
    blocker_lane, blocker_x = None, None
    upper = length * 0.55 if lay.intersection_x is None else lay.intersection_entry_x() - 70.0
    if lay.n_forward >= 2 and rng.random() < BLOCKER_PROB and upper > 50.0:
        blocker_lane = int(rng.integers(lay.n_forward))
        blocker_x = float(rng.uniform(50.0, upper))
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
            count = int(rng.poisson((length + 40) / TRAFFIC_SPACING_M))
            for s in spawn_positions(rng, -40.0, length, count, 14.0):
                if direction > 0 and lane == ego.lane and abs(s - ego.x) < 20.0:
                    continue
                if blocker_x is not None and direction > 0 and lane == blocker_lane and abs(s - blocker_x) < 15.0:
                    continue
                cls = _vehicle_class(rng)
                slow = rng.random() < 0.3
                v_des = float(rng.uniform(3.0, 6.0) if slow else rng.uniform(8.0, 14.0))
                agents.append(Agent(cls, Motion.LANE, s, y, 0.0 if direction > 0 else math.pi, v=v_des, v_des=v_des,
                                    direction=direction))
    # a slow vehicle ahead of the ego in its lane: follow it, or overtake when a lane is free
    if rng.random() < SLOW_LEAD_PROB:
        s = ego.x + float(rng.uniform(25.0, 70.0))
        v = float(rng.uniform(2.5, 6.0))
        lane_y = lay.forward_lane_y(ego.lane)
        agents[:] = [a for a in agents if not (abs(a.y - lane_y) < 0.1 and abs(a.x - s) < 14.0)]
        agents.append(Agent(_vehicle_class(rng), Motion.LANE, s, lay.forward_lane_y(ego.lane), 0.0, v=v, v_des=v))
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
    if rng.random() < CROSSING_PROB:
        for _ in range(int(rng.integers(1, 4))):
            from_right = rng.random() < 0.5
            y0 = lay.road_right_y - 0.3 if from_right else lay.road_left_y + 0.3
            y1 = lay.road_left_y + 0.3 if from_right else lay.road_right_y - 0.3
            v = float(rng.uniform(1.2, 1.6))
            agents.append(Agent(PEDESTRIAN, Motion.CROSSING, lay.crosswalk_x + float(rng.uniform(-1.5, 1.5)), y0,
                                math.pi / 2 if from_right else -math.pi / 2, v=0.0, v_des=v,
                                trigger_m=float(rng.uniform(55.0, 80.0)), cross_to_y=y1))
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


def frame_boxes(sim: SceneSim, frame: int) -> list[Box]:
    """Static structures and every agent's box at `frame`; agent i owns instance id i + 1."""
    boxes = [Box(s.cx, s.cy, 0.0, s.length_x, s.width_y, s.z0, s.z1, s.cls, 0) for s in sim.layout.structures]
    for i, a in enumerate(sim.agents):
        x, y, yaw, _ = a.history[frame]
        w, length, h = a.cls.size_wlh
        boxes.append(Box(x, y, yaw, length, w, GROUND_TOP_Z, GROUND_TOP_Z + h, a.cls.occ_class, i + 1))
    return boxes
