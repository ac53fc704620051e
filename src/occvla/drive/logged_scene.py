"""A synthetic frame's scoring scene (`metrics.pdm_score.ScoringScene`) from the simulator's truth, in
the ego frame of that key frame: every agent within range with its logged future at 10 Hz, the
drivable area (the main road with its shoulders, the crossing road), and the route (the ego's own
logged path from that frame on, so progress is measured along where it drove)."""

from __future__ import annotations

import math

import numpy as np
from shapely import affinity, box, unary_union

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.metrics.pdm_score import ScoredAgent, ScoringScene
from occvla.metrics.plan_tracking import TRACK_DT_S
from occvla.sim.occupancy import global_to_ego_xy
from occvla.sim.scene_sim import SceneSim
from occvla.sim.world import CROSS_ROAD_HALF_LENGTH_M

AGENT_RANGE_M = 80.0  # agents farther than this from the ego cannot matter within 3 s
KERB_RADIUS_M = 5.0
STATIC_CATEGORIES = ("movable_object.",)  # NAVSIM's non-agent objects (a collision with them scores 1/2)


def _to_ego(pose: tuple[float, float, float], xy_T2: np.ndarray, yaw_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = global_to_ego_xy(pose, xy_T2[:, 0], xy_T2[:, 1])
    return np.stack([x, y], axis=1), yaw_T - pose[2]


def _upsample(values_T: np.ndarray) -> np.ndarray:
    """Key-frame values (2 Hz) at 10 Hz over the same span, linearly."""
    t_key = np.arange(len(values_T)) * KEYFRAME_DT_S
    t = np.arange(0.0, t_key[-1] + 1e-9, TRACK_DT_S)
    return np.stack([np.interp(t, t_key, values_T[:, c]) for c in range(values_T.shape[1])], axis=1)


def scoring_scene(sim: SceneSim, frame: int) -> ScoringScene:
    """The scene frame `frame` is scored in; it needs the 3 s future (frame <= num_frames - 1 - 6)."""
    if frame + FUTURE_STEPS >= sim.num_frames:
        raise ValueError(f"frame {frame} of a {sim.num_frames}-frame scene has no full 3 s future to score")
    pose = sim.ego_poses[frame]
    agents = []
    for a in sim.agents:
        hist = np.array(a.history[frame : frame + FUTURE_STEPS + 1])  # (x, y, yaw, v) per key frame
        if math.hypot(hist[0, 0] - pose[0], hist[0, 1] - pose[1]) > AGENT_RANGE_M:
            continue
        fine = _upsample(np.column_stack([hist[:, 0], hist[:, 1], np.unwrap(hist[:, 2]), hist[:, 3]]))
        xy, yaw = _to_ego(pose, fine[:, :2], fine[:, 2])
        w, length, _ = a.cls.size_wlh
        agents.append(ScoredAgent(xy, yaw, fine[:, 3], length, w, not a.cls.category.startswith(STATIC_CATEGORIES)))
    lay = sim.layout
    road = [box(lay.x_min, lay.road_right_y, lay.x_max, lay.road_left_y)]
    if lay.intersection_x is not None:
        half = lay.cross_half_width
        road.append(box(lay.intersection_x - half, -CROSS_ROAD_HALF_LENGTH_M, lay.intersection_x + half,
                        CROSS_ROAD_HALF_LENGTH_M))
    # the intersection's kerbs are rounded (a closing: grow, then shrink), as real corners are: the
    # turn arcs (7-9 m radius) sweep a car's corners over the two strips' sharp inner corner
    area = unary_union(road).buffer(KERB_RADIUS_M).buffer(-KERB_RADIUS_M)
    drivable = affinity.rotate(affinity.translate(area, -pose[0], -pose[1]), -pose[2], origin=(0, 0), use_radians=True)
    route_global = np.array([(x, y) for x, y, _ in sim.ego_poses[frame:]])
    route, _ = _to_ego(pose, route_global, np.zeros(len(route_global)))
    return ScoringScene(tuple(agents), drivable, route)


def logged_plan(sim: SceneSim, frame: int) -> tuple[np.ndarray, float]:
    """The ego's logged 3 s future as a plan (6 waypoints in its ego frame) and its speed then."""
    pose = sim.ego_poses[frame]
    future = np.array([(x, y) for x, y, _ in sim.ego_poses[frame + 1 : frame + 1 + FUTURE_STEPS]])
    xy, _ = _to_ego(pose, future, np.zeros(len(future)))
    return xy, float(sim.ego_speeds[frame])
